"""The backend registry: every refinement backend by name, each built from its typed settings.

One table (:data:`BACKENDS`) serves the node, ``spore replay`` / ``eval`` / ``demo`` and ``bench/`` alike. The
settings of every backend come from one file, ``config/backends.yaml`` (a mapping backend name -> settings),
read by :func:`load_backend_settings`; the core takes its path as an argument and knows no install layout.
A key a backend does not have is an error naming the key, never silently dropped.

    settings = load_backend_settings("config/backends.yaml")
    backend = make_backend("spore_icp", registry, device="cpu", settings=settings["spore_icp"])
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

from spore_core.objects.registry import ObjectRegistry
from spore_core.refiner_api import InitRefiner, Refiner


class BackendError(RuntimeError):
    """A backend that cannot be created (unknown name, bad settings, missing module or weights)."""


@dataclass(frozen=True)
class NoSettings:
    """Settings of a backend that has none (``init``)."""


@dataclass(frozen=True)
class SporeSettings:
    """Settings of the learned backends (``spore``, ``spore_icp``).

    Attributes:
        weights: safetensors checkpoint with its ``.json`` sidecar ("" = the shipped weights).
        refine: :class:`spore_core.agent.refine_params.RefineParams` (iterations, scoring, the ICP polish, ...);
            in YAML its fields stand beside ``weights``.
    """

    weights: str = ""
    refine: Any = None  # RefineParams; None = its defaults (spore_core.agent imports torch, so lazily)


def _icp_settings_type() -> type:
    from spore_core.icp.settings import IcpSettings

    return IcpSettings


def _refine_params_type() -> type:
    from spore_core.agent.refine_params import RefineParams

    return RefineParams


def _fields(cls: type) -> list[str]:
    return [f.name for f in fields(cls)]


def _strict(backend: str, values: Mapping[str, Any], known: list[str]) -> None:
    unknown = sorted(set(values) - set(known))
    if unknown:
        raise BackendError(f"backend {backend!r}: unknown setting(s) {unknown}; known: {sorted(known)}")


def _typed(backend: str, cls: type, values: Mapping[str, Any]) -> Any:
    _strict(backend, values, _fields(cls))
    try:
        return cls(**values)
    except (TypeError, ValueError) as err:
        raise BackendError(f"backend {backend!r}: {err}") from err


def _spore_settings(backend: str, values: Mapping[str, Any]) -> SporeSettings:
    rest = {k: v for k, v in values.items() if k != "weights"}
    if isinstance(rest.get("polish_schedule"), list):
        rest["polish_schedule"] = tuple(rest["polish_schedule"])
    weights = values.get("weights", "")
    if not isinstance(weights, str):
        raise BackendError(f"backend {backend!r}: weights must be a path string, got {weights!r}")
    return SporeSettings(weights, _typed(backend, _refine_params_type(), rest))


def _build_init(settings: NoSettings, registry: ObjectRegistry, device: str) -> Refiner:
    return InitRefiner()


def _build_icp(settings: Any, registry: ObjectRegistry, device: str) -> Refiner:
    from spore_core.icp.refiner import IcpRefiner

    return IcpRefiner(settings)


def _build_spore(settings: SporeSettings, registry: ObjectRegistry, device: str) -> Refiner:
    from spore_core.agent.refiner import SporeRefiner

    try:
        return SporeRefiner(weights=settings.weights or None, device=device, params=settings.refine)
    except (FileNotFoundError, OSError) as err:
        raise BackendError(
            f"cannot load the policy weights ({err}); train them (`spore train`) or use backend 'icp'"
        ) from err


@dataclass(frozen=True)
class BackendSpec:
    """One backend of the registry.

    Attributes:
        name: the name users select (``refiner.backend``, ``--backend``).
        summary: one line for help texts.
        parse: (backend name, YAML mapping) -> typed settings; raises :class:`BackendError` naming a bad key.
        build: (settings, registry, torch device string) -> the :class:`Refiner`.
        defaults: settings used where the file names none (the field defaults of the settings type).
    """

    name: str
    summary: str
    parse: Callable[[str, Mapping[str, Any]], Any]
    build: Callable[[Any, ObjectRegistry, str], Refiner]
    defaults: Mapping[str, Any] = field(default_factory=dict)

    def settings(self, values: Mapping[str, Any] | None = None) -> Any:
        """Typed settings of this backend from ``defaults`` updated by ``values``."""
        return self.parse(self.name, {**self.defaults, **(values or {})})


def _icp_parse(backend: str, values: Mapping[str, Any]) -> Any:
    return _typed(backend, _icp_settings_type(), values)


def _no_parse(backend: str, values: Mapping[str, Any]) -> NoSettings:
    _strict(backend, values, [])
    return NoSettings()


#: the ICP from the initial poses of ``spore_icp`` (``RefineParams.init_icp_schedule``), x 0.05 model diameter
SPORE_ICP_INIT_SCHEDULE = (8.0, 4.0, 2.0, 1.0)
#: the score a refined pose of ``spore_icp`` must gain over its initial pose's (``RefineParams.init_margin``)
SPORE_ICP_INIT_MARGIN = 0.1
#: how much lower the ICP from the initial poses of ``spore_icp`` may score and still win
#: (``RefineParams.init_icp_tolerance``)
SPORE_ICP_INIT_TOLERANCE = 0.005
#: name -> backend, most accurate first (bench/results/refine.json)
BACKENDS: dict[str, BackendSpec] = {
    spec.name: spec
    for spec in (
        BackendSpec(
            "spore_icp",
            "the learned policy, then a short ICP polish per object, competing with an ICP "
            "from the initial poses (most accurate)",
            _spore_settings,
            _build_spore,
            {
                "polish_icp": True,
                "init_icp_schedule": SPORE_ICP_INIT_SCHEDULE,
                "init_icp_tolerance": SPORE_ICP_INIT_TOLERANCE,
                "init_margin": SPORE_ICP_INIT_MARGIN,
            },
        ),
        BackendSpec("spore", "the learned SporeAgent policy alone", _spore_settings, _build_spore),
        BackendSpec("icp", "ICP per object (the tuned baseline)", _icp_parse, _build_icp),
        BackendSpec(
            "icp_p2pl",
            "single-threshold point-to-plane ICP (the paper's P2Pl-ICP baseline)",
            _icp_parse,
            _build_icp,
            {"estimator": "point_to_plane", "schedule": (1.0,)},
        ),
        BackendSpec(
            "icp_c2f",
            "plain coarse-to-fine point-to-plane ICP, 4 -> 2 -> 1 cm (what a user tries first)",
            _icp_parse,
            _build_icp,
            {"estimator": "point_to_plane", "thresholds_m": (0.04, 0.02, 0.01), "iterations": 90},
        ),
        BackendSpec("init", "pass-through: the initial poses", _no_parse, _build_init),
    )
}
BACKEND_NAMES: tuple[str, ...] = tuple(BACKENDS)


def spec_of(name: str) -> BackendSpec:
    """The registry entry of ``name``; :class:`BackendError` listing the names for an unknown one."""
    if name not in BACKENDS:
        raise BackendError(f"unknown backend {name!r}; expected one of {', '.join(map(repr, BACKEND_NAMES))}")
    return BACKENDS[name]


def load_backend_settings(path: str | Path) -> dict[str, Any]:
    """Typed settings of every backend from a YAML file ``{backend name: {setting: value}}``.

    Backends the file does not name get their defaults. Raises :class:`BackendError` naming the file and the
    key for an unreadable file, a non-mapping, an unknown backend or an unknown / invalid setting.
    """
    from spore_core.yaml_io import read_yaml

    path = Path(path)
    try:
        doc = read_yaml(path)
    except (OSError, ValueError) as err:
        raise BackendError(f"backend settings {path}: {err}") from err
    doc = {} if doc is None else doc
    if not isinstance(doc, dict) or not all(isinstance(v, dict) for v in doc.values()):
        raise BackendError(f"backend settings {path}: expected a mapping of backend name -> settings mapping")
    out: dict[str, Any] = {}
    for name in BACKEND_NAMES:
        try:
            out[name] = BACKENDS[name].settings(doc.get(name))
        except BackendError as err:
            raise BackendError(f"{path}: {err}") from err
    unknown = sorted(set(doc) - set(BACKENDS))
    if unknown:
        raise BackendError(f"{path}: unknown backend(s) {unknown}; known: {list(BACKEND_NAMES)}")
    return out


def make_backend(
    name: str,
    registry: ObjectRegistry,
    *,
    device: str = "cpu",
    settings: Any = None,
    hypotheses: int = 1,
    **overrides: Any,
) -> Refiner:
    """The backend ``name`` built from ``settings`` (one entry of :func:`load_backend_settings`; None = the
    defaults), with ``overrides`` (setting -> value; None values are ignored) applied on top, refining
    ``hypotheses`` starting poses per object (:mod:`spore_core.refine.hypotheses`; 1 = the backend itself, named
    ``name``; more = a :class:`~spore_core.refine.hypotheses.MultiHypothesisRefiner` named ``name + "_mh"``).

    Raises:
        BackendError: unknown name or setting, invalid value, or weights that cannot be loaded.
    """
    spec = spec_of(name)
    s = spec.settings() if settings is None else settings
    overrides = {k: v for k, v in overrides.items() if v is not None}
    if overrides:
        s = _override(name, s, overrides)
    try:
        backend = spec.build(s, registry, str(device))
    except ImportError as err:
        raise BackendError(f"{name} backend unavailable ({err}); use backend 'icp' or 'init'") from err
    backend.name = name  # what the user selected, reported on /diagnostics (icp_p2pl is an IcpRefiner)
    from spore_core.refine.hypotheses import with_hypotheses

    try:
        return with_hypotheses(backend, hypotheses)
    except ValueError as err:
        raise BackendError(f"backend {name!r}: {err}") from err


def _override(name: str, settings: Any, overrides: Mapping[str, Any]) -> Any:
    if isinstance(settings, SporeSettings):
        weights = overrides.get("weights", settings.weights)
        rest = {k: v for k, v in overrides.items() if k != "weights"}
        refine = settings.refine if settings.refine is not None else _refine_params_type()()
        _strict(name, rest, _fields(type(refine)))
        return SporeSettings(str(weights), replace(refine, **rest))
    _strict(name, overrides, _fields(type(settings)))
    try:
        return replace(settings, **overrides)
    except (TypeError, ValueError) as err:
        raise BackendError(f"backend {name!r}: {err}") from err
