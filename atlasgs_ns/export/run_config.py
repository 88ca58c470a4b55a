"""Reading a run's config.yml with an error that names the file (nerfstudio's eval_setup gives a YAML traceback)."""

from __future__ import annotations

from pathlib import Path


class RunConfigError(ValueError):
    """The given run config cannot be used; the message starts with its path."""


def read_run_config(path: Path):
    """Parses `path` as the config.yml that ns-train writes -> nerfstudio TrainerConfig, or RunConfigError."""
    import yaml
    from nerfstudio.engine.trainer import TrainerConfig

    path = Path(path)
    if not path.is_file():
        raise RunConfigError(f"{path}: no such config file (pass the config.yml in the run folder)")
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as err:
        raise RunConfigError(f"{path}: cannot be read as text ({err})") from None
    try:
        config = yaml.load(text, Loader=yaml.Loader)  # nerfstudio's own format: python object tags
    except yaml.YAMLError as err:
        mark = getattr(err, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
        problem = getattr(err, "problem", None) or str(err).splitlines()[0]
        raise RunConfigError(f"{path}: not a valid run config, YAML error{where}: {problem}") from None
    except Exception as err:  # an object tag naming a class that no longer exists or does not fit
        raise RunConfigError(f"{path}: not a loadable run config ({type(err).__name__}: {err})") from None
    if not isinstance(config, TrainerConfig):
        raise RunConfigError(f"{path}: not a nerfstudio run config (it holds a {type(config).__name__}); "
                             "pass the config.yml that ns-train wrote in the run folder")
    return config
