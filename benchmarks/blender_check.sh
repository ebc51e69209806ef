#!/bin/sh
# Fit the bundled keypoint sample with `kama fit --animated`, then open animation.glb and
# animation.bvh in Blender (headless) and print what Blender makes of them: bone counts, frame
# ranges, the mesh's and the BVH armature's heights, BVH joints against the glTF armature's.
#
#   benchmarks/blender_check.sh [OUT_FOLDER] [extra kama fit options...]
#
# Needs Blender (Debian: apt-get install blender python3-numpy; the glTF importer uses numpy).
# PYTHON (default .venv/bin/python) and BLENDER (default blender) override the programs.
set -eu
root=$(cd "$(dirname "$0")/.." && pwd)
out=${1:-$root/out/blender_check}
[ $# -gt 0 ] && shift
PY=${PYTHON:-$root/.venv/bin/python}
BLENDER=${BLENDER:-blender}
"$PY" -m kama.cli fit "$root/src/kama/data/sample_keypoints.json" -o "$out" --animated --meshes none "$@"
"$BLENDER" -b --factory-startup --python-exit-code 1 --python "$root/scripts/blender_check.py" -- \
    "$out/animation.glb" "$out/animation.bvh" --json "$out/blender_check.json" 2>&1 \
    | grep -E '^(glb|bvh|first_frame|last_frame|upright|Blender [0-9.]+$)'
