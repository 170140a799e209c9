#!/usr/bin/env bash
# One-step set-up for sonda on a fresh Debian/Ubuntu machine:
#   1. system libraries for headless OpenGL (Mesa's EGL + llvmpipe) and a virtual
#      screen for the preview window (Xvfb), installed with apt when missing and
#      when we may (root or passwordless sudo);
#   2. a virtual environment in .venv with sonda installed editable, test extra included.
# Safe to run again: it only installs what is missing.
set -euo pipefail
cd "$(dirname "$0")"

need=()
ldconfig -p 2>/dev/null | grep -q 'libEGL_mesa.so' || need+=(libegl1 libegl-mesa0 libgl1-mesa-dri libgles2)
ldconfig -p 2>/dev/null | grep -q 'libGLX_mesa.so' || need+=(libgl1 libglx-mesa0)
command -v Xvfb >/dev/null 2>&1 || need+=(xvfb xauth)
if [ ${#need[@]} -gt 0 ]; then
    if [ "$(id -u)" = 0 ]; then apt=(apt-get); elif sudo -n true 2>/dev/null; then apt=(sudo -n apt-get); else apt=(); fi
    if [ ${#apt[@]} -gt 0 ]; then
        echo "install.sh: installing system packages: ${need[*]}"
        DEBIAN_FRONTEND=noninteractive "${apt[@]}" update -qq
        DEBIAN_FRONTEND=noninteractive "${apt[@]}" install -y -qq --no-install-recommends "${need[@]}" >/dev/null
    else
        echo "install.sh: warning: missing system packages (${need[*]}); install them with apt to use the renderer" >&2
    fi
fi

PYTHON=${PYTHON:-python3}
[ -x .venv/bin/python ] || "$PYTHON" -m venv .venv
.venv/bin/python -m pip install -q --upgrade pip
.venv/bin/python -m pip install -q -e '.[test]'
echo "install.sh: sonda installed in $(pwd)/.venv"
