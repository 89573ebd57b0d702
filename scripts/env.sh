# Sourced by the project's commands: creates .venv with the pinned packages once, then activates it.
# Re-installs only when requirements.txt or setup.cfg change.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
stamp=".venv/.installed-$(cat requirements.txt setup.cfg | sha256sum | cut -c1-16)"
if [ ! -f "$stamp" ]; then
  echo "== setting up .venv (pinned packages; first time only) =="
  [ -x .venv/bin/python ] || python3 -m venv .venv
  .venv/bin/python -m pip install -q --upgrade pip >/dev/null 2>&1 || true
  .venv/bin/python -m pip install -q -r requirements.txt
  .venv/bin/python -m pip install -q --no-deps --no-build-isolation -e . >/dev/null
  rm -f .venv/.installed-*
  touch "$stamp"
fi
source .venv/bin/activate
export PYTHONPATH="$root${PYTHONPATH:+:$PYTHONPATH}"
