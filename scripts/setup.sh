#!/usr/bin/env bash
# Create or refresh the project's environment in .venv from the repo's own pinned files.
# On a Jetson (/etc/nv_tegra_release under $TURBO_ROOT, default /; or TURBO_JETSON=1, and
# TURBO_JETSON=0 to skip the detection) the venv is built on JetPack's CUDA PyTorch instead:
# README, "On a Jetson Orin".
set -euo pipefail
cd "$(dirname "$0")/.."

jetson() {
    case "${TURBO_JETSON:-}" in
        1) return 0 ;;
        0) return 1 ;;
        *) [ -f "${TURBO_ROOT:-}/etc/nv_tegra_release" ] ;;
    esac
}

# Prints key=value lines about the interpreter's torch; setup_jetson decides what they mean.
# A package that is there but fails to import (an OSError for a CUDA library JetPack did not
# put on the library path) is "broken:" and the first line of why, not a traceback.
TORCH_CHECK='
import importlib, sys
print("python=%d.%d.%d" % sys.version_info[:3])
def load(name):
    try:
        return importlib.import_module(name)
    except ModuleNotFoundError:
        print(name + "=missing")
    except (ImportError, OSError, RuntimeError) as exc:
        why = (str(exc).splitlines() or [""])[0]
        print("%s=broken:%s: %s" % (name, type(exc).__name__, why))
    raise SystemExit(0)
torch = load("torch")
print("torch=" + torch.__version__)
print("cuda=%s" % (torch.version.cuda if torch.cuda.is_available() else "no"))
torchvision = load("torchvision")
print("torchvision=" + torchvision.__version__)
try:
    torch.ops.torchvision.nms
    print("nms=yes")
except (AttributeError, RuntimeError):
    print("nms=no")
'

# Runs TORCH_CHECK with $1; prints the versions, or one line and exit 2 if it is not usable.
declare -A found
check_torch() {
    local py=$1 report key value
    found=()
    if ! report=$("$py" -c "$TORCH_CHECK"); then
        echo "setup.sh: Jetson: could not run $py to look for JetPack's PyTorch" >&2
        exit 2
    fi
    while IFS='=' read -r key value; do
        found[$key]=$value
    done <<<"$report"
    if [ "${found[torch]:-missing}" = missing ]; then
        echo "setup.sh: Jetson: JetPack's PyTorch is missing for $py: install NVIDIA's torch and torchvision wheels for your JetPack first (README, On a Jetson Orin)" >&2
        exit 2
    fi
    local name
    for name in torch torchvision; do
        if [[ "${found[$name]:-}" == broken:* ]]; then
            echo "setup.sh: Jetson: $name for $py fails to import (${found[$name]#broken:}): a library it was built against is missing or not on the library path; install NVIDIA's wheels made for your JetPack (README, On a Jetson Orin)" >&2
            exit 2
        fi
    done
    if [ "${found[cuda]:-no}" = no ]; then
        echo "setup.sh: Jetson: torch ${found[torch]} for $py has no CUDA: it is not JetPack's build (or this user cannot reach the GPU); install NVIDIA's wheel (README, On a Jetson Orin)" >&2
        exit 2
    fi
    if [ "${found[torchvision]:-missing}" = missing ]; then
        echo "setup.sh: Jetson: torchvision is missing for $py: install NVIDIA's torchvision wheel built for torch ${found[torch]} (README, On a Jetson Orin)" >&2
        exit 2
    fi
    if [ "${found[nms]:-no}" != yes ]; then
        echo "setup.sh: Jetson: torchvision ${found[torchvision]} has no compiled ops (torch.ops.torchvision.nms) for torch ${found[torch]}: install the torchvision wheel built for this torch (README, On a Jetson Orin)" >&2
        exit 2
    fi
    echo "Jetson: python ${found[python]}, torch ${found[torch]} (CUDA ${found[cuda]}), torchvision ${found[torchvision]} (compiled ops load)"
}

setup_jetson() {
    local py=${PYTHON:-python3}
    check_torch "$py"
    if [ -f .venv/pyvenv.cfg ] && ! grep -qx 'include-system-site-packages = true' .venv/pyvenv.cfg; then
        echo "setup.sh: Jetson: .venv was made without --system-site-packages, so it cannot see JetPack's PyTorch: remove .venv and run again" >&2
        exit 2
    fi
    if [ ! -x .venv/bin/python ]; then
        echo "setup.sh: creating .venv with $py, seeing its site packages (JetPack's PyTorch)"
        "$py" -m venv --system-site-packages .venv
    fi
    # The repo's pins with torch/torchvision replaced by the system's: pip keeps JetPack's build
    # (or says which package wants another torch) instead of fetching PyPI's CPU wheel.
    PINS=$(mktemp)
    trap 'rm -f "$PINS"' EXIT
    grep -vE '^(torch|torchvision)==' constraints.txt >"$PINS"
    printf 'torch==%s\ntorchvision==%s\n' "${found[torch]}" "${found[torchvision]}" >>"$PINS"
    install "$PINS" "constraints.txt less its torch/torchvision pins, pinning the system's"
    check_torch .venv/bin/python
}

# Installs .[all,dev] into .venv with the pins file $1 (described by $2), printing what pip
# collects and installs (not the "already satisfied" lines of a refresh) and, while pip is
# quiet (unpacking torch), a line every 30 s; pip's errors and warnings pass on stderr.
install() {
    echo "setup.sh: installing .[all,dev] into .venv with $2 (a fresh .venv downloads several GB: torch with its CUDA libraries)"
    local start=$SECONDS ticker
    (
        waited=0
        while sleep 30 >/dev/null 2>&1 && kill -0 $$ 2>/dev/null; do
            waited=$((waited + 30))
            echo "setup.sh: pip is still installing (${waited} s)"
        done
    ) &
    ticker=$!
    .venv/bin/python -m pip install --disable-pip-version-check -c "$1" -e '.[all,dev]' |
        sed -u -n -E '/^(Collecting|Downloading|Installing|Building|Successfully)/p'
    kill "$ticker" 2>/dev/null || true
    echo "setup.sh: .venv is ready ($((SECONDS - start)) s)"
}

if jetson; then
    setup_jetson
    exit 0
fi

PY=${PYTHON:-python3.11}
if [ ! -x .venv/bin/python ]; then
    echo "setup.sh: creating .venv with $PY"
    "$PY" -m venv .venv
fi
install constraints.txt "the pins of constraints.txt"
