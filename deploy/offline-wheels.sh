#!/bin/sh
# Wheels of the packages an offline GPU node's own Python lacks, so that the GPU check
# (`gspl bench gpu-check`) runs there from the source tree without `make install`:
#
#   sh deploy/offline-wheels.sh [FOLDER] [PYTHON_VERSION]      (defaults: .whl 3.12)
#
# then, on the node (its Python holds torch with CUDA, numpy, msgpack, typer, rich and
# prometheus-client already):
#
#   python3 -m pip install -q --no-index --no-deps --target /tmp/site FOLDER/*.whl
#   PYTHONPATH=/tmp/site:. python3 -m services.cli.main bench gpu-check --out gpu-check.json
#
# pybullet has no wheel for every Python: where it is missing the check's `gspl up` step
# is skipped and says so. FOLDER is left alone if it exists.
set -eu
out=${1:-.whl}
version=${2:-3.12}
if [ -e "$out" ]; then
    echo "$out exists; remove it to fetch the wheels again" >&2
    exit 0
fi
mkdir -p "$out"
for package in "eclipse-zenoh>=1.10,<1.11" "lz4>=4.3,<5" "cryptography==51.0.1" cffi pycparser pybullet==3.2.7; do
    python3 -m pip download -q --no-deps --only-binary=:all: --python-version "$version" \
        --implementation cp --platform manylinux_2_28_x86_64 --platform manylinux_2_17_x86_64 \
        --platform manylinux2014_x86_64 -d "$out" "$package" \
        || echo "no $version wheel for $package" >&2
done
ls "$out" >&2
