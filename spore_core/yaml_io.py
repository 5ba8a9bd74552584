"""Reading the project's YAML files (backend settings, object registries, node parameter files): one reader.

The reader is bounded, so that a hostile or damaged file fails with a clear error instead of exhausting memory:
at most :data:`MAX_YAML_BYTES` are read, aliases (``*name``, the "billion laughs" expansion) are refused, and
nesting deeper than :data:`MAX_YAML_DEPTH` is refused. :func:`short_repr` is for putting a value read from a
file into an error message.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

#: Largest YAML file read (bytes). The project's files are a few KB (config/refiner.yaml 1.5 KB, backends.yaml
#: 1.5 KB; an object registry is ~100 B per object, so 1000 objects are 100 KB): 1 MiB leaves a factor of 10
#: and keeps the parsed document (PyYAML: ~100 x the text in nodes and events at worst) far below 1 GB.
MAX_YAML_BYTES = 1 << 20
#: Deepest nesting of mappings and sequences accepted. Our files nest 3 levels (node: ros__parameters: name);
#: the limit is met before Python's recursion limit in the composer, which would be a RecursionError.
MAX_YAML_DEPTH = 64


def _bounded_loader(text: str) -> Any:
    """A ``yaml.SafeLoader`` for ``text`` that refuses aliases and nesting deeper than :data:`MAX_YAML_DEPTH`."""
    import yaml

    class BoundedLoader(yaml.SafeLoader):
        depth = 0

        def compose_node(self, parent: Any, index: Any) -> Any:
            if self.check_event(yaml.AliasEvent):
                event = self.peek_event()
                raise yaml.YAMLError(
                    f"line {event.start_mark.line + 1}: YAML aliases (*{str(event.anchor)[:40]}) are "
                    "not accepted (anchors and aliases can expand a small file without bound)"
                )
            self.depth += 1
            if self.depth > MAX_YAML_DEPTH:
                mark = self.peek_event().start_mark
                raise yaml.YAMLError(f"line {mark.line + 1}: nested deeper than {MAX_YAML_DEPTH} levels")
            try:
                return super().compose_node(parent, index)
            finally:
                self.depth -= 1

    return BoundedLoader(text)


def read_yaml(path: str | Path) -> Any:
    """The document of the YAML file ``path`` (safe loading: plain data, no Python objects).

    Raises:
        OSError: the file cannot be read; ValueError: it is larger than :data:`MAX_YAML_BYTES`, not UTF-8, not
        valid YAML, uses aliases or nests too deeply (the message names the file).
    """
    with open(path, "rb") as fh:
        raw = fh.read(MAX_YAML_BYTES + 1)  # not the whole file: it may be huge, or endless (a FIFO, /dev/zero)
    if len(raw) > MAX_YAML_BYTES:
        raise ValueError(f"{path}: YAML file larger than the limit of {MAX_YAML_BYTES} bytes")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as err:
        raise ValueError(f"{path}: not UTF-8 text (byte {err.start})") from err
    return load_yaml_text(text, str(path))


def load_yaml_text(text: str, what: str) -> Any:
    """The document of YAML ``text`` read as :func:`read_yaml` reads a file (safe loading, no aliases, bounded
    nesting; at most :data:`MAX_YAML_BYTES` characters); ValueError naming ``what`` otherwise."""
    import yaml

    if len(text) > MAX_YAML_BYTES:
        raise ValueError(f"{what}: YAML text longer than the limit of {MAX_YAML_BYTES} characters")
    loader = _bounded_loader(text)
    try:
        return loader.get_single_data()
    except yaml.YAMLError as err:
        raise ValueError(f"{what}: invalid YAML: {err}") from err
    finally:
        loader.dispose()
