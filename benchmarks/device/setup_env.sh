#!/usr/bin/env bash
# Prepares the GPU machine (see ../shared/device/README.md): installs the carried wheels and this package
# into /tmp/site and restores gsplat's prebuilt CUDA extension. Source it: `source benchmarks/device/setup_env.sh`.
# Sourced, so it must not change the caller's shell options (a `set -e` here used to end the calling
# script at its first grep without a match): the steps run in a function that returns at the first failure.
_atlasgs_setup_env() {
  python3 -m pip install -q --no-index --no-deps --no-compile --target /tmp/site .device/wheels/*.whl || return 1
  python3 -m pip install -q --no-deps --no-index --no-build-isolation --target /tmp/site . >/dev/null 2>&1 \
    || python3 -m pip install --no-deps --no-index --no-build-isolation --target /tmp/site . || return 1
  export PYTHONPATH=/tmp/site
  local ext=$HOME/.cache/torch_extensions/py312_cu130
  mkdir -p "$ext" && tar xzf .device/gsplat-1.4.0-build-py312-cu130-sm90.tgz -C "$ext" || return 1
  find /tmp/site/gsplat/cuda/csrc -type f -exec touch -d 2000-01-01 {} + || return 1
  export MAX_JOBS=16 TORCH_CUDA_ARCH_LIST=9.0 PYTHONUNBUFFERED=1
  python3 -c "import gsplat, torch; from gsplat.cuda._backend import _C; print('gsplat', gsplat.__version__, 'torch', torch.__version__, torch.cuda.get_device_name())"
}
_atlasgs_setup_env
