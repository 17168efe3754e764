"""The Ray side of the executor: a local Ray started here, or an existing cluster (`--ray-address`).

On an existing cluster, before the first item:
* the code: the project's packages travel to the workers in a Ray runtime environment (as the job's
  working directory, uploaded once per run), or, with `ship_code=False`, the cluster's installed copy is used. Either way
  one probe task per node compares that node's code fingerprint (every module's bytes) and the versions
  of the distributions that enter keys with this driver's, and a node that differs is refused in one
  line: its results would carry keys they were not computed under.
* the store: items read their inputs from, and write their outputs into, the artifact store by path
  (as Snakemake's cluster mode assumes a shared filesystem), so the same probe reads a token file the
  driver wrote into the store. Where a node does not see it (`store_mode` "auto"), or always with
  "transfer", the items' store files travel through Ray's object store instead (pipeline.ray_transfer);
  with "shared" such a node is refused in one line. Which of the two a run uses is said in one line.
Items lost with their worker or node are retried (`retries`, Ray's task retries for system failures);
an item whose retries run out fails its stage in one line, and the engine publishes nothing for it.
"""
from __future__ import annotations

import hashlib
import importlib.metadata
import importlib.util
import os
import secrets
import shutil
import socket
import sys
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from pipeline.errors import PipelineError

ENV_PREFIXES = ("MUJOCO_", "PYOPENGL_", "ULAP_")   # environment the items' libraries read, passed to workers


@dataclass
class Deployment:
    """What the cluster's workers must share with this driver."""
    code_root: Path                          # the folder holding the packages (a checkout or site-packages)
    packages: tuple[str, ...]                # shipped and fingerprinted
    store_dir: Path                          # every node must see it at this path
    versions: Callable[[], dict[str, str]] = field(default=lambda: {})   # distributions entering keys
    ship_code: bool = True
    store_mode: str = "auto"                 # pipeline.ray_transfer.MODES: how items reach the store


def code_fingerprint(packages) -> str:
    """sha256 over every module of `packages` as this process imports them: (relative path, bytes)."""
    h = hashlib.sha256()
    for pkg in packages:
        spec = importlib.util.find_spec(pkg)
        if spec is None or not spec.submodule_search_locations:
            h.update(f"{pkg}:absent\n".encode())
            continue
        base = Path(list(spec.submodule_search_locations)[0])
        for p in sorted(base.rglob("*.py")):
            if "__pycache__" in p.parts:
                continue
            h.update(f"{pkg}/{p.relative_to(base).as_posix()}\n".encode())
            h.update(hashlib.sha256(p.read_bytes()).digest())
    return h.hexdigest()


def probe(packages, distributions, token_path: str) -> dict:
    """Run on each node: what it imports and whether it sees the store."""
    from pipeline.environment import ABSENT, _unpackaged_or_absent

    versions = {}
    for d in distributions:   # as pipeline.environment names them: a distribution, or "module:NAME"
        if d.startswith("module:"):
            versions[d] = _unpackaged_or_absent(d.removeprefix("module:"))
            continue
        try:
            versions[d] = importlib.metadata.version(d)
        except importlib.metadata.PackageNotFoundError:
            versions[d] = ABSENT
    try:
        token = Path(token_path).read_text()
    except OSError as exc:
        token = f"unreadable: {exc.strerror or exc}"
    return {"host": socket.gethostname(), "code": code_fingerprint(packages), "versions": versions,
            "token": token, "python": sys.version.split()[0]}


def verdict(node: str, seen: dict, code: str, versions: dict[str, str], token: str, store: Path,
            need_store: bool = True) -> str | None:
    """The one-line refusal for a node whose probe differs from the driver, or None. `need_store`: a node
    must see the store (else its items' files go through the object store)."""
    if need_store and seen["token"] != token:
        return (f"ray: node {node} does not see the artifact store at {store} ({seen['token'][:80]}): items "
                f"read and write it by path, so mount it at that same path on every node (a shared filesystem), or "
                f"let their files travel through Ray's object store (--ray-store auto or transfer)")
    bad = sorted(d for d, v in versions.items() if seen["versions"].get(d) != v)
    if bad:
        d = bad[0]
        return (f"ray: node {node} has {d} {seen['versions'].get(d) or 'absent'}, this driver {versions[d]} "
                f"({len(bad)} distribution(s) differ): install requirements.txt on every node")
    if seen["code"] != code:
        return (f"ray: node {node} runs other code than this driver (fingerprint {seen['code'][:12]} vs "
                f"{code[:12]}): let the run ship its code (the default) or install this version on the cluster")
    return None


class RayCluster:
    def __init__(self, address: str | None, workers: int, deployment: Deployment | None, retries: int):
        self.address, self.workers, self.deployment, self.retries = address, workers, deployment, retries
        self.started = False
        self._remote = None
        self.transfer = False      # items' store files go through Ray's object store (pipeline.ray_transfer)
        self.shipped = None        # the last map's Shipment (its byte counts), with `transfer`

    def _ray(self):
        try:
            import ray
        except ImportError:
            raise PipelineError("--executor ray: the 'ray' package is not installed (pip install 'ray[default]')") \
                from None
        return ray

    def connect(self) -> None:
        ray = self._ray()
        if ray.is_initialized():
            return
        dep = self.deployment
        env_vars = {k: v for k, v in os.environ.items() if k.startswith(ENV_PREFIXES)}
        if self.address:
            if dep is not None and not Path(dep.store_dir).is_absolute():
                raise PipelineError(f"ray: the artifact store path {dep.store_dir} is relative; the cluster's workers "
                                    f"run elsewhere: give it as an absolute path")
            runtime_env = {"env_vars": env_vars}
            staged = None
            if dep is not None and dep.ship_code:
                # the packages alone, as the job's working directory: Ray uploads it once and puts it first
                # on the workers' import path (with no working_dir it would put this driver's current
                # folder there instead, and a node holding another copy at that path would import that)
                staged = Path(tempfile.mkdtemp(prefix="ulap-ray-code-"))
                for pkg in dep.packages:
                    shutil.copytree(Path(dep.code_root) / pkg, staged / pkg,
                                    ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
                runtime_env["working_dir"] = str(staged)
            try:
                ray.init(address=self.address, runtime_env=runtime_env, log_to_driver=False)
            except (ConnectionError, RuntimeError, ValueError) as exc:
                raise PipelineError(f"--ray-address {self.address}: cannot connect: {str(exc).splitlines()[0]}") \
                    from None
            finally:
                if staged is not None:
                    shutil.rmtree(staged, ignore_errors=True)
            self.started = True
            if dep is not None:
                self._check(dep)
        else:
            # a local Ray of its own ("local": without it, ray.init joins any cluster `ray start` left running
            # on this machine); its workers import the same project modules as this process
            env_vars["PYTHONPATH"] = os.pathsep.join(p for p in sys.path if p)
            ray.init(address="local", num_cpus=self.workers, include_dashboard=False, log_to_driver=False,
                     runtime_env={"env_vars": env_vars})
            self.started = True
        self._remote = ray.remote(num_cpus=1, max_retries=self.retries)(_call_shipped if self.transfer else _call)

    def _check(self, dep: Deployment) -> None:
        """One probe per alive node; refuse the first node that differs, else say what was checked."""
        ray = self._ray()
        from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

        dep.store_dir.mkdir(parents=True, exist_ok=True)
        token = secrets.token_hex(16)
        token_path = dep.store_dir / f".ray-probe-{token}"
        token_path.write_text(token)
        try:
            code, versions = code_fingerprint(dep.packages), dict(dep.versions())
            nodes = [n for n in ray.nodes() if n.get("Alive")]
            task = ray.remote(num_cpus=0, max_retries=1)(probe)
            refs = {n["NodeID"]: task.options(scheduling_strategy=NodeAffinitySchedulingStrategy(n["NodeID"], soft=False))
                    .remote(dep.packages, sorted(versions), str(token_path)) for n in nodes}
            # a node that died since the cluster last noticed is listed alive for a while: its probe cannot
            # be placed, and it runs no items either
            gone_errors = tuple(getattr(ray.exceptions, e) for e in ("TaskUnschedulableError", "NodeDiedError")
                                if hasattr(ray.exceptions, e))
            cpus, checked, gone, blind = 0, 0, 0, []
            for n in nodes:
                name = f"{n.get('NodeManagerAddress', '?')} ({n['NodeID'][:8]})"
                try:
                    seen = ray.get(refs[n["NodeID"]], timeout=300)
                except gone_errors:
                    gone += 1
                    continue
                except Exception as exc:   # noqa: BLE001 - any failure to run the probe is the node's
                    raise PipelineError(f"ray: node {name} could not run the pipeline's probe "
                                        f"({type(exc).__name__}: {str(exc).splitlines()[0][:200]})") from None
                why = verdict(name, seen, code, versions, token, dep.store_dir, need_store=dep.store_mode == "shared")
                if why:
                    raise PipelineError(why)
                if seen["token"] != token:
                    blind.append(name)
                cpus += int(n.get("Resources", {}).get("CPU", 0))
                checked += 1
        finally:
            token_path.unlink(missing_ok=True)
        if not checked:
            raise PipelineError(f"--ray-address {self.address}: no live node could run the pipeline's probe")
        how = "shipped from this driver" if dep.ship_code else "installed on the cluster"
        left = f" ({gone} listed node(s) gone)" if gone else ""
        self.transfer = dep.store_mode == "transfer" or bool(blind)
        if not self.transfer:
            store = f"all see the artifact store at {dep.store_dir} (shared filesystem)"
        elif blind:
            store = (f"{len(blind)} do not see the artifact store at {dep.store_dir} (first {blind[0]}): items' "
                     f"store files travel through Ray's object store")
        else:
            store = "items' store files travel through Ray's object store (--ray-store transfer)"
        print(f"ray: {checked} node(s){left}, {cpus} CPU(s), same code ({how}, {code[:12]}) and {len(versions)} "
              f"distribution versions; {store}", file=sys.stderr)

    def map(self, fn, items: list, desc: str, progress, record) -> list:
        ray = self._ray()
        self.connect()
        fn_ref = ray.put(fn)
        if self.transfer:
            from pipeline.ray_transfer import Shipment

            self.shipped = ship = Shipment(self.deployment.store_dir, ray.put)
            refs = [self._remote.remote(fn_ref, item, ship.root, ship.prepare(item)) for item in items]
        else:
            refs = [self._remote.remote(fn_ref, item) for item in items]
        index = {ref: i for i, ref in enumerate(refs)}
        results: list = [None] * len(items)
        pending = list(refs)
        try:
            while pending:
                done, pending = ray.wait(pending, num_returns=1)
                for ref in done:
                    try:
                        out = ray.get(ref)
                        if self.transfer:
                            out, files = out
                            ship.receive(files)
                        results[index[ref]] = record(out)
                    except ray.exceptions.RayTaskError as exc:     # the item raised: as a local run would
                        raise exc.as_instanceof_cause() from None
                    except ray.exceptions.RayError as exc:         # lost with its worker or node, retries spent
                        raise PipelineError(
                            f"ray: {desc} item {index[ref]} was lost {self.retries + 1} times "
                            f"({type(exc).__name__}: {str(exc).splitlines()[0][:160]}); nothing was published, "
                            f"rerun when the cluster is healthy") from None
                    progress.update()
        except BaseException:
            for ref in pending:
                ray.cancel(ref, force=True)
            raise
        return results

    def close(self) -> None:
        if self.started:
            self._ray().shutdown()
            self.started = False


def _call(fn, item):   # Ray remote functions must be plain functions
    return fn(item)


def _call_shipped(fn, item, store: str, packs):
    import ray

    from pipeline.ray_transfer import run_shipped

    return run_shipped(fn, item, store, packs, ray.get)
