#!/usr/bin/env bash
# A separate virtual environment with the real `lerobot` LeRobotDataset reader, for
# tests/ulap/io/test_lerobot.py::test_real_lerobot_reader_opens_export (skipped where it is absent).
# lerobot 0.5+ needs Python >= 3.12, for which no CPU torch wheel is at hand here; lerobot 0.4.4 is the
# newest release for Python 3.11 and reads the same dataset format (CODEBASE_VERSION "v3.0").
# No CUDA: torch 2.13.0 CPU from the local wheels, torchvision 0.28.0 --no-deps (its wheel is built
# against CUDA torch: its compiled ops do not load, so its fake-op registrations are emptied; lerobot
# uses only torchvision.transforms). Video frames cannot be decoded with it (lerobot 0.4's pyav path
# needs torchvision.io.VideoReader, removed in torchvision 0.28): the video test checks metadata only.
set -euo pipefail
VENV=${1:-/tmp/lerobot-venv}
PY=${PYTHON311:-python3.11}
"$PY" -m venv "$VENV"
"$VENV/bin/pip" install -q --no-deps lerobot==0.4.4 torch==2.13.0
"$VENV/bin/pip" install -q --no-deps torchvision==0.28.0
"$VENV/bin/pip" install -q "datasets>=4,<5" "huggingface-hub>=0.34.2,<0.36" pandas pyarrow numpy pillow \
    "packaging<26" jsonlines einops av draccus==0.10.0 deepdiff termcolor sympy networkx jinja2 accelerate \
    imageio-ffmpeg
SITE=$("$VENV/bin/python" -c "import sysconfig; print(sysconfig.get_paths()['purelib'])")
echo '"""Emptied: this torchvision wheel is built against CUDA torch; its ops do not load on CPU torch."""' \
    > "$SITE/torchvision/_meta_registrations.py"
HF_HUB_OFFLINE=1 "$VENV/bin/python" -c "from lerobot.datasets.lerobot_dataset import LeRobotDataset; print('lerobot reader ok')"
