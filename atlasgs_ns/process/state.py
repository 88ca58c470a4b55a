"""Which stages of `atlasgs-process-data` are finished in OUT, so that a re-run resumes.

OUT/process_state.json records the input (path and a fingerprint of its files) and, per finished stage,
a key: the hash of that stage's options and of the previous stage's key. A stage is skipped when its
recorded key matches; changing an option reruns that stage and every later one. An OUT that holds files
but no state file, or the state of another input, is refused.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Dict, List, Optional

from atlasgs_ns.data.contract import IMAGE_EXTENSIONS, SceneDataError
from atlasgs_ns.file_modes import replace_atomically

STATE_FILE = "process_state.json"
VERSION = 1


def input_fingerprint(path: Path) -> str:
    """Hash of the names, sizes and modification times of the input video or of the folder's images."""
    path = Path(path)
    if path.is_file():
        files = [path]
    else:
        files = sorted(p for p in path.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_EXTENSIONS)
    digest = hashlib.sha1()
    for f in files:
        stat = f.stat()
        digest.update(f"{f.name}\0{stat.st_size}\0{stat.st_mtime_ns}\n".encode())
    return digest.hexdigest()


def stage_key(previous: str, options: dict) -> str:
    return hashlib.sha1((previous + json.dumps(options, sort_keys=True, default=str)).encode()).hexdigest()


class ProcessState:
    def __init__(self, out: Path, input_path: Path, data: Optional[dict] = None):
        self.out = Path(out)
        self.path = self.out / STATE_FILE
        self.data = data or {"version": VERSION, "input": str(Path(input_path).resolve()),
                             "fingerprint": input_fingerprint(input_path), "stages": {}}

    @classmethod
    def open(cls, out: Path, input_path: Path) -> "ProcessState":
        """The state of OUT for this input; OUT absent or empty gives a fresh one. Refuses an OUT that
        holds other files, or the result of another input (or of this input since changed)."""
        out, input_path = Path(out), Path(input_path)
        check_separate(input_path, out)
        if out.exists() and not out.is_dir():
            raise SceneDataError(out, "exists and is not a folder; choose another output folder")
        if not out.is_dir() or not any(out.iterdir()):
            return cls(out, input_path)
        path = out / STATE_FILE
        if not path.is_file():
            raise SceneDataError(out, f"is not empty and has no {STATE_FILE}: it holds files that atlasgs-process-data "
                                 "did not write. Choose a new or empty output folder")
        try:
            data = json.loads(path.read_text(encoding="utf-8"))
        except (json.JSONDecodeError, UnicodeDecodeError) as err:
            raise SceneDataError(path, f"unreadable state file ({err}); delete OUT to start again") from None
        resolved = str(input_path.resolve())
        if data.get("version") != VERSION or data.get("input") != resolved:
            raise SceneDataError(out, f"holds the result of another input ({data.get('input')}), not {resolved}; "
                                 "choose another output folder")
        if data.get("fingerprint") != input_fingerprint(input_path):
            raise SceneDataError(out, f"was made from {resolved} before its files changed; choose another output "
                                 "folder (or delete this one) to process the new input")
        return cls(out, input_path, data)

    def is_done(self, stage: str, key: str) -> bool:
        return self.data["stages"].get(stage, {}).get("key") == key

    def result(self, stage: str) -> dict:
        return self.data["stages"][stage].get("result", {})

    def finish(self, stage: str, key: str, result: dict, later: List[str]) -> None:
        """Records `stage` as done (forgetting the stages in `later`, which depend on it) and saves."""
        stages: Dict[str, dict] = self.data["stages"]
        for name in later:
            stages.pop(name, None)
        stages[stage] = {"key": key, "result": result}
        self.save()

    def forget(self, stages: List[str]) -> None:
        for name in stages:
            self.data["stages"].pop(name, None)
        self.save()

    def save(self) -> None:
        replace_atomically(self.path, (json.dumps(self.data, indent=2, default=str) + "\n").encode("utf-8"))


def check_separate(input_path: Path, out: Path) -> None:
    """OUT must not be the input, lie inside an input folder, or contain the input (INPUT is never written)."""
    src, dst = Path(input_path).resolve(), Path(out).resolve()
    if dst == src or (src.is_dir() and src in dst.parents):
        raise SceneDataError(out, f"is or lies inside the input {src}; nothing is written there, choose an output "
                             "folder outside it")
    if dst in src.parents:
        raise SceneDataError(out, f"contains the input {src}; choose an output folder that does not")
