"""Reading the project's YAML files (backend settings, object registries, node parameter files): one reader."""
from __future__ import annotations

from pathlib import Path
from typing import Any


def read_yaml(path: str | Path) -> Any:
    """The document of the YAML file ``path`` (``yaml.safe_load``: plain data, no Python objects).

    Raises:
        OSError: the file cannot be read; ValueError: it is not valid YAML (the message names the file).
    """
    import yaml

    text = Path(path).read_text(encoding="utf-8")
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError as err:
        raise ValueError(f"{path}: invalid YAML: {err}") from err
