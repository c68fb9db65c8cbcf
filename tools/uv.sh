# Sourced by tools/lock and tools/check-newest: sets $uv to uv $UV_VERSION (the one on PATH if it is that version,
# else one installed from PyPI into ~/.cache/hsgon/uv-VERSION on first use).
UV_VERSION=0.13.15
uv=$(command -v uv || true)
if [ -z "$uv" ] || [ "$("$uv" --version | cut -d' ' -f2)" != "$UV_VERSION" ]; then
  _uv_tool="${XDG_CACHE_HOME:-$HOME/.cache}/hsgon/uv-$UV_VERSION"
  if [ ! -x "$_uv_tool/bin/uv" ]; then
    python3 -m venv "$_uv_tool"
    "$_uv_tool/bin/python" -m pip install -q --disable-pip-version-check "uv==$UV_VERSION"
  fi
  uv="$_uv_tool/bin/uv"
fi
