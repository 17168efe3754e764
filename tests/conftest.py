import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
DEMO = Path(__file__).resolve().parent / "demo_project"


class DemoProject:
    """A private copy of the demonstration DAG, driven through its CLI in subprocesses."""

    def __init__(self, root: Path):
        self.root = root
        self.env = dict(os.environ, PYTHONPATH=f"{REPO}{os.pathsep}{root}")

    def cli(self, *args, check=True, timeout=120, script="demo_app.py"):
        proc = subprocess.run([sys.executable, script, *args], cwd=self.root, env=self.env,
                              capture_output=True, text=True, timeout=timeout)
        if check and proc.returncode != 0:
            raise AssertionError(f"demo {' '.join(args)} exited {proc.returncode}:\n{proc.stderr}")
        return proc

    def python(self, code: str, check=True, timeout=120):
        """Run Python code in the demo root (APP importable from demo_app), as the CLI would."""
        proc = subprocess.run([sys.executable, "-c", code], cwd=self.root, env=self.env,
                              capture_output=True, text=True, timeout=timeout)
        if check and proc.returncode != 0:
            raise AssertionError(f"demo python exited {proc.returncode}:\n{proc.stderr}")
        return proc

    def meta(self, stage: str, manifest: str = "base") -> dict:
        """manifest.json of the stage's artifact last built for `manifest`."""
        import json

        return json.loads((self.artifact_dir(stage, manifest) / "manifest.json").read_text())

    def artifact_dir(self, stage: str, manifest: str = "base") -> Path:
        import json

        key = json.loads((self.root / "artifacts" / stage / f"latest-{manifest}.json").read_text())["key"]
        return self.root / "artifacts" / stage / key[:16]

    def popen(self, *args):
        return subprocess.Popen([sys.executable, "demo_app.py", *args], cwd=self.root, env=self.env,
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)

    def wait_for(self, pattern: str, under: str = ".locks", timeout: float = 30.0) -> None:
        """Until a file matching `pattern` appears under artifacts/<under> (e.g. a running stage's lock)."""
        import time

        folder = self.root / "artifacts" / under
        deadline = time.time() + timeout
        while time.time() < deadline and not any(folder.glob(pattern)):
            time.sleep(0.05)

    def ran(self, proc) -> set[str]:
        return {line.split()[0].strip("[]") for line in proc.stderr.splitlines() if " ran " in line and line.startswith("[")}

    def manifest(self, text: str, name: str = "base"):
        (self.root / "manifests" / f"{name}.toml").write_text(text)

    def artifact_files(self, stage: str) -> dict[str, bytes]:
        out = {}
        for d in sorted((self.root / "artifacts" / stage).iterdir()):
            if d.is_dir():
                for p in sorted(d.rglob("*")):
                    if p.is_file() and p.name != "manifest.json":
                        out[f"{d.name}/{p.relative_to(d)}"] = p.read_bytes()
        return out


@pytest.fixture
def demo(tmp_path):
    root = tmp_path / "demo"
    shutil.copytree(DEMO, root, ignore=shutil.ignore_patterns("artifacts", "__pycache__"))
    return DemoProject(root)


# ---- the suite leaves no process behind -----------------------------------------------------------
# multiprocessing's helpers live as long as the interpreter that started them, by design
_HELPERS = ("multiprocessing.resource_tracker", "multiprocessing.forkserver")


def _descendants(root: int) -> dict[int, str]:
    """{pid: command line} of the live (not zombie) processes below `root` (Linux /proc; {} elsewhere)."""
    parents: dict[int, int] = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if fields[0] != "Z":
            parents[int(stat.parent.name)] = int(fields[1])
    found, frontier = {}, [root]
    while frontier:
        pid = frontier.pop()
        for child, parent in parents.items():
            if parent == pid and child not in found:
                try:
                    cmd = (Path("/proc") / str(child) / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
                except OSError:
                    continue
                found[child] = cmd.strip()
                frontier.append(child)
    return {pid: cmd for pid, cmd in found.items() if not any(h in cmd for h in _HELPERS)}


@pytest.fixture(scope="session", autouse=True)
def no_process_left_behind():
    yield
    import time

    deadline = time.monotonic() + 10.0
    left = _descendants(os.getpid())
    while left and time.monotonic() < deadline:
        time.sleep(0.5)
        left = _descendants(os.getpid())
    assert not left, f"processes left running by the test suite: {left}"


class RayTestCluster:
    """A real two-node Ray cluster on this machine, started with the `ray` CLI as a user would: a head
    node (1 CPU) and a second node (1 CPU, resource `second`); the pipeline connects to it as a client
    through `address`. `other` holds a modified copy of the `pipeline` package, to ship as code that
    differs from the driver's."""

    def __init__(self):
        import socket
        import tempfile

        self.ray = str(Path(sys.executable).parent / "ray")
        self.base = Path(tempfile.mkdtemp(prefix="rayt", dir="/tmp"))   # short: Ray's socket paths are limited
        other = self.base / "other"
        shutil.copytree(REPO / "pipeline", other / "pipeline", ignore=shutil.ignore_patterns("__pycache__"))
        with open(other / "pipeline" / "memory.py", "a") as fh:
            fh.write("\nOTHER_VERSION = True\n")
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            self.port = s.getsockname()[1]
        self.address = f"127.0.0.1:{self.port}"
        env = dict(os.environ, RAY_USAGE_STATS_ENABLED="0")
        self._cli("start", "--head", "--port", str(self.port), "--node-ip-address", "127.0.0.1", "--num-cpus", "1",
                  "--include-dashboard", "false", "--temp-dir", str(self.base / "t"), env=env)
        self.env, self.other = env, other
        self.ensure_second()

    def ensure_second(self) -> None:
        """Start the second node unless it is running."""
        if self.raylet("second") is None:
            self._cli("start", "--address", self.address, "--node-ip-address", "127.0.0.1", "--num-cpus", "1",
                      "--resources", '{"second": 1}', env=self.env)

    def start_blind(self, hidden: Path) -> bool:
        """A third node (1 CPU, resource `blind`) that does not see the folder `hidden`: it runs in a mount
        namespace of its own with an empty tmpfs over that folder, as a node without the shared filesystem
        would. False where mount namespaces are not permitted (unprivileged containers)."""
        hidden.mkdir(parents=True, exist_ok=True)
        start = " ".join([self.ray, "start", "--address", self.address, "--node-ip-address", "127.0.0.1",
                          "--num-cpus", "1", "--resources", "'{\"blind\": 1}'"])
        proc = subprocess.run(["unshare", "--mount", "--propagation", "private", "sh", "-c",
                               f"mount -t tmpfs tmpfs {hidden} && {start}"],
                              env=self.env, capture_output=True, text=True, timeout=240)
        return proc.returncode == 0

    def kill_node(self, resource: str) -> bool:
        """SIGKILL the raylet whose resources name `resource`, and every process under it (its workers);
        False when no such raylet runs."""
        import signal

        raylet = self.raylet(resource)
        if raylet is None:
            return False
        children = subprocess.run(["pgrep", "-P", str(raylet)], capture_output=True, text=True).stdout.split()
        for pid in [raylet, *map(int, children)]:
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
        return True

    def _cli(self, *args, env=None):
        proc = subprocess.run([self.ray, *args], env=env or os.environ, capture_output=True, text=True, timeout=240)
        if proc.returncode != 0:
            raise AssertionError(f"ray {' '.join(args[:2])} exited {proc.returncode}:\n{proc.stderr[-3000:]}")

    def raylet(self, resource: str) -> int | None:
        """The pid of this cluster's raylet whose resources name `resource` (the second node's: "second")."""
        for d in Path("/proc").iterdir():
            if d.name.isdigit():
                try:
                    cmd = (d / "cmdline").read_bytes().replace(b"\0", b" ")
                except OSError:
                    continue
                if b"/raylet " in cmd and resource.encode() in cmd and str(self.base).encode() in cmd:
                    return int(d.name)
        return None

    def stop(self):
        subprocess.run([self.ray, "stop", "--force"], capture_output=True, timeout=120)
        shutil.rmtree(self.base, ignore_errors=True)


@pytest.fixture(scope="session")
def ray_cluster():
    pytest.importorskip("ray")
    cluster = RayTestCluster()
    try:
        yield cluster
    finally:
        cluster.stop()
