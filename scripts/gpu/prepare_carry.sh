#!/usr/bin/env bash
# Fill the ignored folders that the GPU scripts carry to the device machine (run here, from the
# repository root, with ../shared beside it and the package registries reachable):
#   .whl      the wheels of ../shared/wheels plus what they miss on Python 3.12 there: tensorly and nerfacc
#             (ns-train imports them: splatfacto, the method list), moderngl + glcontext (fidelity renders over EGL)
#   .gpudata  the lego scene, the meshes the scripts use, gsplat 1.5.3 as a fallback build
#   .gl       the EGL / GL loader packages (device README)
# Then: run(command="ITERS=3000 bash scripts/gpu/all.sh", carry=[".whl", ".gl", ".gpudata"]).
# A gsplat extension built there comes back as gsplat_cuda.so.xz: put it into .gpudata/ and the
# next machine loads it instead of compiling (about 200 s).
set -e
cd "$(dirname "$0")/../.."
S=../shared
for d in .whl .gpudata .gl; do grep -qx "/$d/" .git/info/exclude || echo "/$d/" >> .git/info/exclude; done
mkdir -p .whl .gpudata/meshes .gpudata/alt .gl
cp -n $S/wheels/*.whl .whl/
PIP="python3 -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp"
PLAT="--platform manylinux_2_28_x86_64 --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64 --platform manylinux1_x86_64"
$PIP $PLAT -d .whl tensorly==0.10.0 nerfacc==0.5.2 moderngl==5.13.0 glcontext==3.1.0
$PIP $PLAT -d .gpudata/alt gsplat==1.5.3
[ -d .gpudata/lego ] || cp -r $S/data/multiview/lego .gpudata/
cp -n $S/data/meshes/car/libigl_truck_shrec09.obj $S/data/meshes/car/khronos_CesiumMilkTruck.glb \
  $S/data/meshes/table/gonzalez2018/Table10.obj .gpudata/meshes/
if [ -z "$(ls .gl/*.deb 2>/dev/null)" ]; then
  mkdir -p /tmp/amd64/partial
  o='-oAPT::Architecture=amd64 -oAPT::Architectures=amd64 -oDir::State::Lists=/tmp/amd64'
  apt-get $o update -qq && (cd .gl && apt-get $o download libvulkan1 libegl1 libglvnd0 libopengl0 libgl1 libglx0 libgles2)
fi
du -sh .whl .gpudata .gl
