#!/usr/bin/env bash
# The paper's preset on a GPU, measured in one go (issue 31): training throughput and its per-step split at batch
# 4, 8 and 16, torchrun with --resume, a DDP (NCCL) smoke, pseudo-gt --dense and predict seconds a frame, and the
# first steps' losses beside a CPU run. benchmarks/gpu_check.py says what each case measures; it writes
# gpu_check.json (every figure), gpu_check.txt (the table, printed last) and gpu_check.log into $OUT when set,
# else into --out or a new temp folder. Exit status 1 when a case failed or a check did not pass.
#
#   bash benchmarks/gpu_check.sh --device cuda            # on the GPU machine: about 4-6 minutes, 540 s at most
#   bash benchmarks/gpu_check.sh --device cpu --steps 2   # the same cases on a CPU, as a test of the suite
#                                                         # (tiny preset: kitti takes 9 s a step on 2 cores)
# Every other option is passed on to gpu_check.py (--help lists them).
#
# Run from the repository root; nothing is installed: PYTHONPATH is set to the root. What sct_core imports beyond
# what the CUDA image holds (torch, numpy, scipy, opencv-python-headless and tqdm are there) travels
# as wheels in .whl/ and is unpacked into /tmp/site when .whl/ exists. Once, on the machine that starts the run, in
# the repository root:
#   echo /.whl/ >> .git/info/exclude
#   python3 -m pip download --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
#     --platform manylinux_2_28_x86_64 --platform manylinux_2_27_x86_64 --platform manylinux_2_17_x86_64 \
#     --platform manylinux2014_x86_64 --platform manylinux1_x86_64 -d .whl \
#     tyro==1.0.17 docstring-parser==0.18.0 typeguard==4.7.0 msgspec==0.23.0 typing-extensions==4.16.0
# (0.5 MB; tyro wants typing-extensions >= 4.14, newer than the image may hold) and the device call names .whl in
# its carry list; it needs no other path:
#   run(command="bash benchmarks/gpu_check.sh --device cuda", carry=[".whl"], timeout_s=600)
set -o pipefail
cd "$(dirname "$0")/.." || exit 2
ROOT=$(pwd)
PY=${PYTHON:-python3}
if [ -d .whl ] && ls .whl/*.whl >/dev/null 2>&1; then
    "$PY" -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target /tmp/site .whl/*.whl \
        || { echo "gpu_check: installing the carried wheels from .whl/ failed" >&2; exit 2; }
    export PYTHONPATH=/tmp/site${PYTHONPATH:+:$PYTHONPATH}
fi
export PYTHONPATH=$ROOT${PYTHONPATH:+:$PYTHONPATH}
export PYTHONUNBUFFERED=1
"$PY" -c "import torch, numpy, scipy, cv2, tqdm, tyro, msgspec" \
    || { echo "gpu_check: a package sct_core needs is missing (see the wheels in this script's header)" >&2; exit 2; }
# A hard stop over the script's own budget (540 s by default), so that a hung case cannot hold the machine.
timeout -k 10 590 "$PY" benchmarks/gpu_check.py "$@"
