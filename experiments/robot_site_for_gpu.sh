#!/usr/bin/env bash
# Packs franky-control, franky-sim and their C++ libraries (pinocchio, coal, eigenpy, boost,
# assimp, ...) for Python 3.12 into one tarball small enough for the device machine's 64 MiB
# carry, beside the mujoco / mujoco-mjx / brax wheels (.whl/): every wheel for manylinux_2_28
# x86-64 is installed into a folder, then C++ headers, static libraries, CMake files, the
# meshes' .dae copies (MuJoCo loads the .obj ones) and every shared library no Python extension
# needs (the NEEDED closure, read with readelf) are removed; xz -9: ~27 MB. On the device:
#   tar -xJf robot_site.tar.xz -C /tmp; P=/tmp/site312
#   PYTHONPATH=$P:$P/cmeel.prefix/lib/python3.12/site-packages LD_LIBRARY_PATH=$P/cmeel.prefix/lib:$P/cmeel.prefix/lib64
# (cmeel's packages need both: pip --target skips their .pth). Used 2026-12-25 for step 13 of
# pending_gpu_runs.sh (docs/journal/robot.md, "On one H200: the stand-in's tasks").
#   bash experiments/robot_site_for_gpu.sh [OUT.tar.xz]
set -euo pipefail
out=$(realpath -m "${1:-robot_site.tar.xz}")
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
wheels=(franky-control==2.0.0 franky-sim==1.0.4 websockets==17.4 pin==4.1.0 libpinocchio==4.1.0
        coal==3.0.3 libcoal==3.0.3 eigenpy==3.13.0 cmeel==0.62.0 cmeel-boost==1.90.0
        cmeel-urdfdom==6.0.0 cmeel-assimp==6.0.5 cmeel-console-bridge==1.0.2.3
        cmeel-octomap==1.10.0 cmeel-qhull==8.0.2.1 cmeel-tinyxml2==11.0.0 cmeel-zlib==1.3.2)
pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
  --platform manylinux_2_28_x86_64 --platform manylinux1_x86_64 -d "$work/wheels" "${wheels[@]}"
site="$work/site312"
pip install -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
  --platform manylinux_2_28_x86_64 --target "$site" "$work"/wheels/*.whl
rm -rf "$site"/cmeel.prefix/{include,share,bin} "$site/bin" "$site/hppfcl"
find "$site" \( -name '*.a' -o -name '*.dae' \) -delete
find "$site" -type d \( -name cmake -o -name __pycache__ \) -prune -exec rm -rf {} +
python3 - "$site" <<'PY'
import glob, os, subprocess, sys
os.chdir(sys.argv[1])
libs = {os.path.basename(p): p for d in ("cmeel.prefix/lib", "cmeel.prefix/lib64")
        for p in glob.glob(f"{d}/*.so*")}
roots = [p for p in glob.glob("**/*.so*", recursive=True) if p not in libs.values()]
def needed(path):
  out = subprocess.run(["readelf", "-d", path], capture_output=True, text=True).stdout
  return [line.split("[")[1].split("]")[0] for line in out.splitlines() if "(NEEDED)" in line]
keep, todo = set(), list(roots)
while todo:
  for name in needed(todo.pop()):
    if name in libs and name not in keep:
      keep.add(name)
      todo.append(libs[name])
kept = {os.path.realpath(libs[n]) for n in keep}
for name, path in libs.items():
  if name not in keep and os.path.realpath(path) not in kept:
    os.remove(path)
print(f"{len(roots)} extension modules need {len(keep)} of {len(libs)} shared libraries")
PY
tar -cf - -C "$work" site312 | xz -9 -T0 > "$out"
ls -la "$out"
