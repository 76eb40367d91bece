"""Typed parameters: each stage declares a frozen pydantic model that rejects unknown keys,
and reads its own top-level section of params.yaml through `load_section`."""

from __future__ import annotations

from pathlib import Path
from typing import TypeVar

from pydantic import BaseModel, ConfigDict, ValidationError

from pipeline.errors import ParamsError


class StrictModel(BaseModel):
    """Base of every params model: frozen, unknown keys rejected."""

    # defer_build: the validators are built on first use, not at import (`whyfail STAGE --help`
    # defines every model of the stage and validates none).
    model_config = ConfigDict(extra="forbid", frozen=True, defer_build=True)


M = TypeVar("M", bound=StrictModel)


def parse_params(model: type[M], raw: dict | None, where: str) -> M:
    """Validate `raw` as `model`; ParamsError naming `where` and each bad key otherwise."""
    try:
        return model.model_validate(raw or {})
    except ValidationError as e:
        problems = "; ".join(
            f"{'.'.join(str(p) for p in err['loc']) or '(root)'}: {err['msg']}" for err in e.errors()
        )
        raise ParamsError(f"{where}: invalid params: {problems}") from None


def load_section(path: str | Path, section: str, model: type[M]) -> M:
    """Read top-level key `section` of the YAML file `path` as `model`."""
    import yaml  # here: `whyfail STAGE --help` reads no params file

    path = Path(path)
    try:
        raw = yaml.safe_load(path.read_text()) or {}
    except FileNotFoundError:
        raise ParamsError(f"{path}: params file not found") from None
    except yaml.YAMLError as e:
        raise ParamsError(f"{path}: not valid YAML: {e}") from None
    if section not in raw:
        raise ParamsError(f"{path}: no top-level key {section!r}")
    return parse_params(model, raw[section], f"{path}:{section}")
