#!/usr/bin/env bash
# Prepares the GPU machine (see ../shared/device/README.md): installs the carried wheels and this package
# into /tmp/site and restores gsplat's prebuilt CUDA extension. Source it: `source benchmarks/device/setup_env.sh`.
set -e
python3 -m pip install -q --no-index --no-deps --no-compile --target /tmp/site .device/wheels/*.whl
python3 -m pip install -q --no-deps --no-index --no-build-isolation --target /tmp/site . >/dev/null 2>&1 \
  || python3 -m pip install --no-deps --no-index --no-build-isolation --target /tmp/site .
export PYTHONPATH=/tmp/site
ext=$HOME/.cache/torch_extensions/py312_cu130
mkdir -p "$ext" && tar xzf .device/gsplat-1.4.0-build-py312-cu130-sm90.tgz -C "$ext"
find /tmp/site/gsplat/cuda/csrc -type f -exec touch -d 2000-01-01 {} +
export MAX_JOBS=16 TORCH_CUDA_ARCH_LIST=9.0 PYTHONUNBUFFERED=1
python3 -c "import gsplat, torch; from gsplat.cuda._backend import _C; print('gsplat', gsplat.__version__, 'torch', torch.__version__, torch.cuda.get_device_name())"
