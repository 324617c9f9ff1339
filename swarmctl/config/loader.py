"""Read mission and vehicle files. The only module that parses YAML.

Every problem becomes a :class:`~swarmctl.errors.ConfigError` whose text is one line,
``<file>: <key.path>: <what is wrong>``.
"""

from __future__ import annotations

import os
import re
from collections.abc import Hashable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

import yaml
from pydantic import BaseModel, ValidationError

from ..errors import ConfigError
from .mission import Mission, Problem, consistency
from .vehicle import VehicleProfile

M = TypeVar("M", bound=BaseModel)

BUILTIN_VEHICLES = Path(__file__).resolve().parents[2] / "vehicles"
"""The profiles shipped in the repository (``vehicles/``)."""


@dataclass(frozen=True, slots=True)
class VehicleSettings:
    """One vehicle's effective settings: its ``vehicles.fleet`` entry over the mission over its profile."""

    id: int
    """From 1."""
    profile: VehicleProfile
    profile_path: Path
    altitude_m: float
    url: str | None
    """None: the built-in SITL (or ``vehicles.base_port``)."""
    sysid: int | None
    link: str
    """``pymavlink`` or ``mavsdk``."""
    mesh: tuple[str, int]
    """(host, port) where this vehicle's agent takes its neighbours' messages."""
    feed: str | None = None
    """Where the vehicle's swarm sensors arrive, when not on its autopilot link."""

    def summary(self) -> dict[str, object]:
        """The settings as plain values, for ``swarmctl check``."""
        return {
            "id": self.id, "profile": self.profile.name, "autopilot": self.profile.autopilot, "link": self.link,
            "url": self.url or "built-in SITL", "sysid": self.sysid if self.sysid is not None else "auto",
            "altitude_m": self.altitude_m, "setpoint": self.profile.setpoint, "max_speed": self.profile.max_speed,
            "max_accel": self.profile.max_accel, "mesh": f"{self.mesh[0]}:{self.mesh[1]}",
            "feed": self.feed or "autopilot link",
        }


@dataclass(frozen=True, slots=True)
class LoadedMission:
    """A validated mission, its vehicle profile, and the warnings found while checking it.

    ``profile`` is the mission's (``vehicles.profile``): the controller's limits and setpoint kind come from it.
    ``fleet`` holds every vehicle's effective settings, in id order.
    """

    mission: Mission
    profile: VehicleProfile
    path: Path
    profile_path: Path
    warnings: tuple[Problem, ...]
    fleet: tuple[VehicleSettings, ...]

    def separation_limit(self) -> float:
        """m: ``safety.min_separation``, else twice the largest airframe span in the fleet (0: no limit)."""
        limit = self.mission.safety.min_separation
        if limit is not None:
            return limit
        return 2.0 * max((v.profile.span for v in self.fleet), default=self.profile.span)


MAX_BYTES = 1_000_000
"""Largest mission or profile file read (a 4096-vehicle mission with its positions is about 100 kB)."""
MAX_DEPTH = 32
"""Deepest nesting of lists and mappings a file may have (the schemas need 4)."""
MAX_VALUES = 1_000_000
"""Most values (scalars, lists, mappings) a file may hold once its aliases are expanded: a few
lines of anchors and aliases can otherwise stand for billions of values ("billion laughs")."""

_STR_TAG = "tag:yaml.org,2002:str"
_MERGE_TAG = "tag:yaml.org,2002:merge"


class _StrictLoader(yaml.SafeLoader):
    """safe_load that refuses duplicate keys (a silently overwritten key is a classic typo), keys that are
    not strings, merge keys, recursive aliases, and documents nested too deeply or too large once their
    aliases are expanded; a value its tag cannot make (``!!float abc``, ``2024-13-01``) is a YAML error."""

    _depth = 0

    def compose_node(self, parent: yaml.Node | None, index: Any) -> yaml.Node:
        # The composer recurses once per level: stop long before Python's recursion limit.
        self._depth += 1
        try:
            if self._depth > MAX_DEPTH:
                mark = self.peek_event().start_mark
                raise yaml.composer.ComposerError(None, None, f"nested deeper than {MAX_DEPTH} levels", mark)
            return super().compose_node(parent, index)
        finally:
            self._depth -= 1

    def construct_object(self, node: yaml.Node, deep: bool = False) -> Any:
        try:
            return super().construct_object(node, deep=deep)
        except (ValueError, TypeError, ArithmeticError, LookupError, AttributeError) as exc:
            raise yaml.constructor.ConstructorError(
                None, None, f"cannot read {node.tag.rsplit(':', 1)[-1]} value: {exc}", node.start_mark
            ) from None


def _check_nodes(root: yaml.Node) -> None:
    """Refuse recursive aliases, non-string keys, and documents too deep or too large once expanded.

    Aliases make the node graph a DAG (or a cycle): sizes and depths are memoised per node, and the walk
    keeps its own stack so that it cannot hit the recursion limit."""
    size: dict[int, int] = {}
    depth: dict[int, int] = {}
    stack: list[tuple[yaml.Node, bool]] = [(root, False)]
    active: set[int] = set()
    while stack:
        node, done = stack.pop()
        key = id(node)
        if isinstance(node, yaml.ScalarNode):
            size[key], depth[key] = 1, 0
            continue
        if isinstance(node, yaml.MappingNode):
            children = [n for pair in node.value for n in pair]
            for key_node, _ in node.value:
                if key_node.tag == _MERGE_TAG:
                    raise yaml.composer.ComposerError(
                        None, None, "merge keys (<<) are not supported", key_node.start_mark
                    )
                if not isinstance(key_node, yaml.ScalarNode) or key_node.tag != _STR_TAG:
                    shown = (
                        _shown(key_node.value) if isinstance(key_node, yaml.ScalarNode)
                        else "a list" if isinstance(key_node, yaml.SequenceNode) else "a mapping"
                    )
                    raise yaml.composer.ComposerError(
                        None, None, f"a key must be a string, got {shown}", key_node.start_mark
                    )
        else:
            children = list(node.value)
        if done:
            active.discard(key)
            size[key] = 1 + sum(size[id(c)] for c in children)
            depth[key] = 1 + max((depth[id(c)] for c in children), default=0)
            if size[key] > MAX_VALUES:
                raise yaml.composer.ComposerError(
                    None, None, f"more than {MAX_VALUES} values once aliases are expanded", node.start_mark
                )
            if depth[key] > MAX_DEPTH:
                raise yaml.composer.ComposerError(
                    None, None, f"nested deeper than {MAX_DEPTH} levels once aliases are expanded", node.start_mark
                )
            continue
        if key in size:
            continue
        if key in active:
            raise yaml.composer.ComposerError(None, None, "an alias refers to itself", node.start_mark)
        active.add(key)
        stack.append((node, True))
        for child in children:
            if id(child) in active:
                raise yaml.composer.ComposerError(None, None, "an alias refers to itself", child.start_mark)
            if id(child) not in size:
                stack.append((child, False))


def _mapping(loader: _StrictLoader, node: yaml.MappingNode) -> dict[Any, Any]:
    seen: set[Any] = set()
    for key_node, _ in node.value:
        key = loader.construct_object(key_node)
        if not isinstance(key, Hashable):
            raise yaml.constructor.ConstructorError(None, None, "a key must be a string", key_node.start_mark)
        if key in seen:
            raise yaml.constructor.ConstructorError(None, None, f"duplicate key {key!r}", key_node.start_mark)
        seen.add(key)
    return loader.construct_mapping(node)


_StrictLoader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _mapping)
# PyYAML reads YAML 1.1, whose floats need a dot and a signed exponent: 1e-1 and 1.0e7 would be strings.
# YAML 1.2's notation is what every other reader (and a user) takes for a number; resolved after 1.1's.
_StrictLoader.add_implicit_resolver(
    "tag:yaml.org,2002:float", re.compile(r"^[-+]?(?:\.[0-9]+|[0-9]+(?:\.[0-9]*)?)(?:[eE][-+]?[0-9]+)?$"),
    list("-+0123456789."))


def _one_line(text: str) -> str:
    """``text`` with its line breaks (and other control characters) shown escaped."""
    return "".join(c if c.isprintable() else repr(c)[1:-1] for c in text)


def _load(text: str) -> Any:
    loader = _StrictLoader(text)
    try:
        node = loader.get_single_node()
        if node is None:
            return None
        _check_nodes(node)
        return loader.construct_document(node)
    finally:
        loader.dispose()


def yaml_value(text: str) -> Any:
    """One YAML value read as mission files are (``--set``): the same numbers, limits and refusals."""
    return _load(text)


def read_yaml(path: Path) -> dict[str, Any]:
    """The top-level mapping of a YAML file."""
    src = str(path)
    try:
        if path.stat().st_size > MAX_BYTES:
            raise ConfigError(f"larger than {MAX_BYTES // 1_000_000} MB: a mission or profile is a few kB "
                              "(is this the right file?)", source=src)
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError("no such file", source=src) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(_one_line(f"cannot read: {exc}"), source=src) from None
    try:
        data = _load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f"line {mark.line + 1}, column {mark.column + 1}: " if mark else ""
        what = getattr(exc, "problem", None) or (str(exc).splitlines() or [type(exc).__name__])[0]
        raise ConfigError(_one_line(f"not valid YAML ({where}{what})"), source=src) from None
    if data is None:
        raise ConfigError("the file is empty", source=src)
    if not isinstance(data, dict):
        raise ConfigError(f"must be a mapping of keys, got {type(data).__name__}", source=src)
    return data


def _key(loc: tuple[int | str, ...], data: Any = None, kind: str = "missing") -> str:
    """The key path of a pydantic error location in ``data``, without pydantic's labels of union members
    (``vehicles.altitude``, not ``vehicles.altitude.constrained-float``) and motion kinds; ``kind`` is
    the error's type (only a ``missing`` error ends on a key the data does not have)."""
    out = ""
    skip_tag = False
    node = data
    for i, part in enumerate(loc):
        if skip_tag:
            skip_tag = False
            continue
        if isinstance(part, int):
            out += f"[{part}]"
            node = node[part] if isinstance(node, list) and -len(node) <= part < len(node) else None
            continue
        if node is not None and not isinstance(node, dict):
            continue  # a label of the union member that was tried on this value
        if isinstance(node, dict) and part not in node and (i < len(loc) - 1 or kind != "missing"):
            continue  # likewise, on a mapping (a missing key is always the last part)
        out += ("." if out else "") + _one_line(str(part))
        skip_tag = part == "motion"
        node = node.get(part) if isinstance(node, dict) else None
    return out or "(top level)"


def _shown(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 40 else text[:37] + "..."


def _message(err: dict[str, Any]) -> str:
    kind, ctx, got = err["type"], err.get("ctx") or {}, err.get("input")
    bounds = {"greater_than": ">", "greater_than_equal": ">=", "less_than": "<", "less_than_equal": "<="}
    if kind in bounds:
        limit = next(iter(ctx.values()))
        shown_limit = f"{limit:g}" if isinstance(limit, (int, float)) else str(limit)
        return f"must be {bounds[kind]} {shown_limit}, got {_shown(got)}"
    if kind == "extra_forbidden":
        return "unknown key"
    if kind == "missing":
        return "missing required key"
    if kind == "finite_number":
        return f"must be a finite number, got {_shown(got)}"
    if kind in ("float_type", "float_parsing", "int_type", "int_parsing", "int_from_float"):
        want = "a number" if kind.startswith("float") else "an integer"
        if kind == "float_type" and isinstance(got, int) and not isinstance(got, bool):
            return f"is too large for a number, got {_shown(got)}"
        return f"must be {want}, got {type(got).__name__} {_shown(got)}"
    if kind == "bool_type":
        return f"must be true or false, got {_shown(got)}"
    if kind == "string_type":
        return f"must be a string, got {type(got).__name__} {_shown(got)}"
    if kind == "literal_error":
        return f"must be one of {ctx.get('expected')}, got {_shown(got)}"
    if kind in ("tuple_type", "list_type"):
        return f"must be a list, got {type(got).__name__} {_shown(got)}"
    if kind in ("too_short", "too_long"):
        return (
            f"must have {'at least' if kind == 'too_short' else 'at most'} "
            f"{ctx.get('min_length', ctx.get('max_length'))} items, got {ctx.get('actual_length')}"
        )
    if kind in ("model_type", "model_attributes_type", "dict_type"):
        return f"must be a mapping of keys, got {type(got).__name__} {_shown(got)}"
    if kind == "union_tag_invalid":
        return f"unknown kind {ctx.get('tag')!r} (expected one of {ctx.get('expected_tags')})"
    if kind == "union_tag_not_found":
        return "missing key 'kind'"
    return str(err["msg"])


def validate(model: type[M], data: dict[str, Any], source: str) -> M:
    """``model`` from ``data``, or the first problem as a one-line ConfigError."""
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        errs = exc.errors()
        first = errs[0]
        more = f" (and {len(errs) - 1} more)" if len(errs) > 1 else ""
        raise ConfigError(_message(first) + more, source=source, key=_key(first["loc"], data, first["type"])) from None


def load_profile(path: Path) -> VehicleProfile:
    """A vehicle profile from ``vehicles/<name>.yaml``."""
    return validate(VehicleProfile, read_yaml(path), str(path))


def resolve_profile(name: str, mission_path: Path, key: str = "vehicles.profile") -> Path:
    """Where the profile ``name`` lives: a path relative to the mission (if it contains ``/`` or ends in
    ``.yaml``), else the first ``<name>.yaml`` in ``$SWARMCTL_VEHICLES``, ``<mission dir>/vehicles`` (a run
    directory keeps its profile there), ``<mission dir>/../vehicles``, or the shipped profiles."""
    if name.endswith((".yaml", ".yml")) or "/" in name:
        return (mission_path.parent / name).resolve()
    dirs = [Path(d) for d in os.environ.get("SWARMCTL_VEHICLES", "").split(os.pathsep) if d]
    dirs += [mission_path.parent / "vehicles", mission_path.parent.parent / "vehicles", BUILTIN_VEHICLES]
    for d in dirs:
        candidate = d / f"{name}.yaml"
        if candidate.is_file():
            return candidate
    known = sorted(p.stem for p in BUILTIN_VEHICLES.glob("*.yaml"))
    raise ConfigError(
        f"unknown vehicle profile {name!r} (shipped: {', '.join(known)})",
        source=str(mission_path),
        key=key,
    )


def load_mission(path: str | os.PathLike[str], overrides: dict[str, Any] | None = None) -> LoadedMission:
    """Read, validate and cross-check a mission and its vehicle profile.

    ``overrides`` maps top-level keys to new values (``seed``, ``duration``) before validation, so
    command-line values go through the same checks.
    """
    p = Path(path)
    data = read_yaml(p)
    data.update(overrides or {})
    mission = validate(Mission, data, str(p))
    profile_path = resolve_profile(mission.vehicles.profile, p)
    profile = load_profile(profile_path)
    errors, warnings = consistency(mission)
    if errors:
        key, msg = errors[0]
        raise ConfigError(msg, source=str(p), key=key)
    fleet, fleet_warnings = _fleet(mission, p, profile, profile_path)
    if fleet_warnings:
        warnings = [*warnings, *fleet_warnings]
    if any(e.altitude is not None for e in mission.vehicles.fleet or ()) or len({v.profile_path for v in fleet}) > 1:
        # Every consumer reads altitudes through Mission.altitudes: bake the effective ones into the mission
        # once, here, so that the world, the agents, the emulator and the run directory agree.
        vehicles = mission.vehicles.model_copy(update={"altitude": tuple(v.altitude_m for v in fleet)})
        mission = mission.model_copy(update={"vehicles": vehicles})
    return LoadedMission(
        mission=mission, profile=profile, path=p, profile_path=profile_path, warnings=tuple(warnings), fleet=fleet
    )


def _url_problem(url: str, autopilot: str) -> str | None:
    """Why ``url`` cannot reach a vehicle of ``autopilot`` (None: it can): a cflib URI for a Crazyflie, a
    MAVLink URL for the others."""
    if autopilot == "crazyflie":
        from ..link.crazyflie import uri_problem  # the grammars live with their links

        return uri_problem(url)
    from ..link.url import parse_url

    try:
        parse_url(url)
    except ValueError as exc:
        return str(exc)
    return None


def _fleet(
    mission: Mission, path: Path, default: VehicleProfile, default_path: Path
) -> tuple[tuple[VehicleSettings, ...], list[Problem]]:
    """Every vehicle's effective settings, and warnings for profiles weaker than the controller's."""
    v = mission.vehicles
    loaded: dict[Path, VehicleProfile] = {default_path: default}
    out: list[VehicleSettings] = []
    warnings: list[Problem] = []
    alts = v.altitude
    mesh = mission.comms.mesh
    index = {e.id: k for k, e in enumerate(v.fleet or ())}
    for i in range(v.count):
        vid = i + 1
        e = v.entry(vid)
        key = f"vehicles.fleet[{index.get(vid)}]"
        prof_path = default_path
        if e is not None and e.profile is not None:
            prof_path = resolve_profile(e.profile, path, f"{key}.profile")
        if prof_path not in loaded:
            loaded[prof_path] = load_profile(prof_path)
        prof = loaded[prof_path]
        if prof is not default and (prof.max_speed < default.max_speed or prof.max_accel < default.max_accel):
            warnings.append((f"{key}.profile", f"{prof.name} allows {prof.max_speed:g} m/s, {prof.max_accel:g} m/s^2, "
                             f"less than the controller's {default.name} ({default.max_speed:g} m/s, "
                             f"{default.max_accel:g} m/s^2): the controller can ask vehicle {vid} for more "
                             "than it does"))
        if e is not None and e.altitude is not None:
            alt = float(e.altitude)
        elif alts is not None:
            alt = float(alts[i] if isinstance(alts, tuple) else alts)
        else:
            alt = float(prof.altitude)
        url, sysid = (e.url, e.sysid) if e is not None else (None, None)
        if url is not None:
            why = _url_problem(url, prof.autopilot)
            if why is not None:
                raise ConfigError(why, source=str(path), key=f"{key}.url")
        if v.base_port is not None:
            url, sysid = f"udpin:127.0.0.1:{v.base_port + i}", vid
        link = (e.link if e is not None else None) or v.link or getattr(prof, "link", None) or "pymavlink"
        if link == "mavsdk" and prof.autopilot != "px4":
            where = f"{key}.link" if e is not None and e.link is not None else "vehicles.link"
            raise ConfigError(f"vehicle {vid}: link: mavsdk drives PX4 vehicles; its profile {prof.name} is "
                              f"{prof.autopilot} (use link: pymavlink)", source=str(path), key=where)
        if e is not None and e.mesh is not None:
            host, _, port = e.mesh.rpartition(":")
            where = (host, int(port))
        else:
            where = (mesh.host, mesh.base_port + i)
        feed = None if e is None else e.feed
        if feed is None and mission.sensors.source != "world":  # the sensor bridge's measurements come here
            feed = f"udpin:127.0.0.1:{mission.sensors.feed_base_port + i}"
        out.append(VehicleSettings(id=vid, profile=prof, profile_path=prof_path, altitude_m=alt, url=url,
                                   sysid=sysid, link=link, mesh=where, feed=feed))
    return tuple(out), warnings
