"""A `Config` checked in full: its plain values (`Config.validate`) and the names it gives the stages' registries.

`skyloc.config` imports no stage, so that every stage can read its own settings; the names of searches,
estimators and registration methods live in the modules that define them (`skyloc.search.SEARCHES`,
`skyloc.estimators.ESTIMATORS`, `registration.register.METHODS`, …) and are checked here, above both. Whatever reads a
config a person wrote (a TOML file, command-line options, a map's manifest) goes through this module.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib

from skyloc.config import Config
from skyloc.errors import SkylocError
from skyloc.estimators import check_kind
from skyloc.registration import register
from skyloc.search import check_method


def validate(config: Config, where: str = "config") -> Config:
    """Raise one SkylocError starting with `where` (the file the values came from) for a value or name no stage
    can use; return the config."""
    try:
        config.validate()
    except SkylocError as exc:  # Config.validate says "config: …"
        raise SkylocError(str(exc).replace("config:", f"{where}:", 1)) from None
    check_method(config.search.method, where)
    check_kind(config.estimator.kind, where)
    e = config.estimator
    if e.refine_method not in register.METHODS or e.refine_matching not in register.MATCHING \
            or e.refine_model not in register.MODELS:
        raise SkylocError(f"{where}: estimator.refine_method must be one of {', '.join(register.METHODS)}, "
                          f"refine_matching one of {', '.join(register.MATCHING)}, "
                          f"refine_model one of {', '.join(register.MODELS)}")
    if e.refine_matching == "lighterglue" and "xfeat" not in e.refine_method.split("+"):
        raise SkylocError(f"{where}: estimator.refine_matching lighterglue matches xfeat keypoints: it needs "
                          f"refine_method xfeat or a cascade with xfeat (got {e.refine_method})")
    return config


def from_dict(data: dict[str, Any], where: str = "config") -> Config:
    """`Config.from_dict` (unknown keys and tables are errors), then the names checked."""
    return validate(Config.from_dict(data, where), where)


def load_config(path: Path | None) -> Config:
    """The defaults, overridden by a TOML file when given."""
    if path is None:
        return Config()
    try:
        data = tomllib.loads(Path(path).read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise SkylocError(f"{path}: config file not found") from None
    except IsADirectoryError:
        raise SkylocError(f"{path}: a folder, not a TOML config file") from None
    except OSError as exc:
        raise SkylocError(f"{path}: cannot read the config file ({exc.strerror})") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise SkylocError(f"{path}: not valid TOML ({exc})") from None
    return from_dict(data, where=str(path))
