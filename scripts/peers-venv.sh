#!/usr/bin/env bash
# Build .venv-peers: the project beside d3rlpy 2.8.1 (TD3+BC, IQL, CQL) for baselines.peers.
#
#   scripts/peers-venv.sh            (or: make peers-venv)
#   PYTHON=python3.11 VENV=.venv-peers scripts/peers-venv.sh
#
# A venv of its own because d3rlpy 2.8.1 pins gymnasium==1.0.0 and requirements.lock has
# 1.4. Everything else comes from requirements.lock, so numpy, scipy, scikit-learn and the
# pipeline's packages are the main venv's versions. torch is pinned to 2.13.0: that CPU
# build lies on this machine's disk, while a plain `torch` (or d3rlpy's torch>=2.5) would
# pull a CUDA build of several GB. Not used by CI; nothing here is in requirements.lock.
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-python3}
VENV=${VENV:-.venv-peers}
TORCH=${TORCH:-torch==2.13.0}
D3RLPY=${D3RLPY:-d3rlpy==2.8.1}

"$PYTHON" -c 'import sys; v = sys.version_info[:2]; sys.exit(0 if (3, 11) <= v < (3, 14) else "Python 3.11-3.13 is needed, found %d.%d: set PYTHON=python3.11 (for example)" % v)'
t0=$(date +%s)
"$PYTHON" -m venv "$VENV"
"$VENV/bin/python" -m pip install -q --upgrade pip
# 1. torch first, so that nothing later can ask for another build
"$VENV/bin/python" -m pip install -q "$TORCH"
# 2. the lock without its gymnasium pin, then d3rlpy (which brings gymnasium 1.0.0 and gym)
grep -v -i '^gymnasium==' requirements.lock > "$VENV/requirements-peers.txt"
"$VENV/bin/python" -m pip install -q -r "$VENV/requirements-peers.txt"
"$VENV/bin/python" -m pip install -q "$TORCH" "$D3RLPY"
# 3. the project itself, editable, with no dependency resolution of its own
"$VENV/bin/python" -m pip install -q --no-deps -e .
"$VENV/bin/python" -c 'import d3rlpy, gymnasium, torch, baselines.peers as p; print("peers venv:", "d3rlpy", d3rlpy.__version__, "torch", torch.__version__, "gymnasium", gymnasium.__version__)'
"$VENV/bin/python" -m pip freeze --exclude-editable > "$VENV/freeze.txt"
touch "$VENV/.installed"
echo "built $VENV in $(( $(date +%s) - t0 )) s (pip freeze in $VENV/freeze.txt)"
