#!/usr/bin/env bash
# The GPU check of issue 20, on a machine with a GPU, from anywhere in the checkout:
#   bench/gpu_check.sh                   # render.device = auto (the first GPU backend with a device)
#   DEVICE=optix bench/gpu_check.sh      # one backend
# 1. tests/test_gpu_parity.py: box room and scan-like building, CPU vs GPU (depth, normals, class,
#    colour, boundaries);
# 2. bench/render.py on the ~1M-face building at 512 spp: seconds per rig of the CPU route and of
#    the GPU route in one run, their ratio and the paper's dataset projected from the GPU rig time;
# 3. bench/fixed_cost.py on the GPU: the first shard of a process (kernel loading, scene upload)
#    against later shards.
# Exit status: 2 where Blender finds no device of a named backend, 3 where it finds no GPU at all
# (nothing measured either way), else that of the parity test.
set -uo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
DEVICE=${DEVICE:-auto}

"$PY" - "$DEVICE" <<'PYEOF' || exit $?
import sys
from v360.errors import ConfigError
from v360.render import devices, params
try:
    choice = devices.check_at_start(params.RenderParams(device=sys.argv[1]))
except ConfigError as e:
    print(f"gpu_check: {e}", file=sys.stderr)
    sys.exit(2)
if not choice.on_gpu:
    print(f"gpu_check: {choice.note}; nothing to measure", file=sys.stderr)
    sys.exit(3)
print(f"# gpu_check: render.device = {sys.argv[1]!r} -> {devices.device_words(choice.as_record())}")
PYEOF

echo "# 1/3 parity: tests/test_gpu_parity.py (V360_PARITY_DEVICE=$DEVICE)"
V360_PARITY_DEVICE=$DEVICE "$PY" -m pytest -q -rs -p no:cacheprovider tests/test_gpu_parity.py
parity=$?
echo "# 2/3 bench/render.py: CPU route and render.device=$DEVICE, ~1M faces, 512 spp, 512x256, one rig"
"$PY" bench/render.py --device "$DEVICE" --samples 512 --faces 1000000 --demo '' --default-cameras 0 --skip-embree
echo "# 3/3 bench/fixed_cost.py on render.device=$DEVICE: first shard (cold) vs later shards (warm)"
"$PY" bench/fixed_cost.py --device "$DEVICE" --faces 1000000
echo "# parity test exit status: $parity"
exit $parity
