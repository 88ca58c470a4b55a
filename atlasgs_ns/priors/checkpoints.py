"""Local model folders: where they are expected, what must be in them, and the device to run on.

Nothing is downloaded at run time. A missing or incomplete folder raises `MissingWeightsError`
saying which Hugging Face repository to download and where to put it.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Optional

import torch

from atlasgs_ns.data.contract import SceneDataError

DEFAULT_DEPTH_REPO = "depth-anything/Depth-Anything-V2-Small-hf"
DEFAULT_SEMANTICS_REPO = "facebook/mask2former-swin-large-ade-semantic"
MODELS_DIR_ENV = "ATLASGS_MODELS"
WEIGHT_FILES = ("model.safetensors", "pytorch_model.bin", "model.safetensors.index.json", "pytorch_model.bin.index.json")


class MissingWeightsError(SceneDataError):
    """A model folder is absent or incomplete; the message says what to download and where."""


def default_models_dir() -> Path:
    """$ATLASGS_MODELS, else ~/.cache/atlasgs_ns/models."""
    env = os.environ.get(MODELS_DIR_ENV)
    return Path(env) if env else Path.home() / ".cache" / "atlasgs_ns" / "models"


def default_model_path(models_dir: Path, repo: str) -> Path:
    """models_dir/<repository name>, e.g. models_dir/Depth-Anything-V2-Small-hf."""
    return Path(models_dir) / repo.split("/")[-1]


def download_hint(repo: str, folder: Path) -> str:
    return (f"download {repo} on a machine with internet access with "
            f"`huggingface-cli download {repo} --local-dir {folder}` and copy the folder to {folder}")


def check_model_folder(folder: Path, repo: str, option: str) -> Path:
    """Checks that `folder` holds a transformers checkpoint (config, weights, image processor).

    `repo` is the suggested Hugging Face repository, `option` the CLI option that sets the folder.
    """
    folder = Path(folder).expanduser()
    hint = f"{download_hint(repo, folder)}, or pass another checkpoint folder with {option}"
    if not folder.is_dir():
        raise MissingWeightsError(folder, f"model folder not found; {hint}")
    missing = [name for name in ("config.json", "preprocessor_config.json") if not (folder / name).is_file()]
    if not any((folder / name).is_file() for name in WEIGHT_FILES):
        missing.append(" or ".join(WEIGHT_FILES[:2]))
    if missing:
        raise MissingWeightsError(folder, f"incomplete model folder, missing {', '.join(missing)}; {hint}")
    return folder


def load_checked_model(folder: Path, repo: str, option: str, model_type: str, label: str, model_class):
    """(folder, model, image processor) of a local transformers checkpoint of `model_type`.

    The folder is checked first (check_model_folder); a folder holding another kind of model raises
    MissingWeightsError naming `label` and the expected `model_type`.
    """
    from transformers import AutoConfig, AutoImageProcessor

    folder = check_model_folder(folder, repo, option)
    config = AutoConfig.from_pretrained(folder, local_files_only=True)
    if config.model_type != model_type:
        raise MissingWeightsError(folder, f"holds a '{config.model_type}' model, not {label} (model_type "
                                  f"'{model_type}'); expected e.g. {repo}")
    model = model_class.from_pretrained(folder, local_files_only=True)
    processor = AutoImageProcessor.from_pretrained(folder, local_files_only=True, use_fast=False)
    return folder, model, processor


def pick_device(device: Optional[str] = None) -> torch.device:
    """The requested device, else the first CUDA GPU when there is one, else the CPU."""
    if device:
        return torch.device(device)
    return torch.device("cuda" if torch.cuda.is_available() else "cpu")
