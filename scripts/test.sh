#!/usr/bin/env bash
# The test command: sets up .venv if needed, then runs the whole suite on the CPU.
source "$(dirname "$0")/env.sh"
# Small CPU ops gain nothing from threads and lose a lot when the cores are shared.
export OMP_NUM_THREADS="${OMP_NUM_THREADS:-1}"
python -m pytest "$@"
