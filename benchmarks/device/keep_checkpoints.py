"""Packs the last checkpoint of each named benchmark run, without optimiser state, for re-export on another machine.

    python3 benchmarks/device/keep_checkpoints.py RUNS OUT.tgz METHOD...

RUNS/METHOD holds one ns-train output (config.yml, nerfstudio_models/step-*.ckpt). The archive holds, per method,
METHOD/config.yml and METHOD/nerfstudio_models/step-N.ckpt with only 'step' and 'pipeline' (what nerfstudio's
eval_setup loads), so a 3,000-step run of the full scene fits in the few MiB a GPU call may return.
"""
from __future__ import annotations

import sys
import tarfile
import tempfile
from pathlib import Path

import torch


def last_run(runs: Path, method: str) -> Path:
    configs = sorted((runs / method).rglob("config.yml"), key=lambda p: p.stat().st_mtime)
    if not configs:
        raise FileNotFoundError(f"{runs / method}: no config.yml of a finished training")
    return configs[-1].parent


def main(argv: list[str]) -> int:
    runs, archive, methods = Path(argv[0]), Path(argv[1]), argv[2:]
    with tempfile.TemporaryDirectory() as tmp, tarfile.open(archive, "w:gz") as tar:
        for method in methods:
            try:
                run = last_run(runs, method)
                ckpts = sorted((run / "nerfstudio_models").glob("step-*.ckpt"))
                if not ckpts:
                    raise FileNotFoundError(f"{run}: no checkpoint")
            except FileNotFoundError as err:
                print(f"keep_checkpoints: {err}", file=sys.stderr)
                continue
            state = torch.load(ckpts[-1], map_location="cpu", weights_only=False)
            slim = Path(tmp) / f"{method}.ckpt"
            torch.save({"step": state["step"], "pipeline": state["pipeline"]}, slim)
            tar.add(run / "config.yml", arcname=f"{method}/config.yml")
            tar.add(slim, arcname=f"{method}/nerfstudio_models/{ckpts[-1].name}")
            print(f"kept {method}: {ckpts[-1].name}, {slim.stat().st_size / 2**20:.1f} MiB")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
