# Sourced by scripts/demo and scripts/test: make sure .venv exists and holds
# the project (editable) with the extras named in LFH_EXTRAS.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
venv="$root/.venv"
py="${PYTHON:-python3}"
stamp="$venv/.lfh-installed"
want="$(cat "$root/setup.cfg" "$root/pyproject.toml" | sha256sum | cut -c1-16)-${LFH_EXTRAS:-none}"
if [ ! -x "$venv/bin/python" ]; then
  echo "[lfh] creating virtual environment in .venv" >&2
  "$py" -m venv "$venv"
fi
if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$want" ]; then
  echo "[lfh] installing lfh_casadi and its dependencies into .venv" >&2
  "$venv/bin/python" -m pip install --quiet --upgrade pip >&2
  spec="."
  [ -n "${LFH_EXTRAS:-}" ] && spec=".[${LFH_EXTRAS}]"
  (cd "$root" && "$venv/bin/python" -m pip install --quiet -e "$spec") >&2
  echo "$want" > "$stamp"
fi
export PATH="$venv/bin:$PATH"
