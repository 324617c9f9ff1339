"""Fuzzed mission and vehicle files (issue 5, section 3): a valid mission or one clean line, nothing else.

Every example is either loaded (a LoadedMission) or refused with a ConfigError whose text is one line that
names the file (and the key, for a problem with one key). Any other exception, a warning (pytest turns
them into errors), a second line or an example slower than the deadline is a failure.

Structured examples start from the shipped missions and profiles and mutate them; raw examples are bytes,
text and hostile YAML (alias bombs, tags, deep nesting, BOMs, duplicate keys...). Hypothesis is
derandomized, so CI runs the same examples every time.
"""

from __future__ import annotations

import contextlib
import copy
import io
import math
import signal
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from swarmctl.cli import main
from swarmctl.config import LoadedMission, load_mission, load_profile
from swarmctl.config.loader import BUILTIN_VEHICLES
from swarmctl.errors import ConfigError
from tests.conftest import MISSIONS

MISSION_DOCS = [yaml.safe_load(p.read_text()) for p in sorted(MISSIONS.glob("*.yaml"))]
PROFILE_DOCS = [yaml.safe_load(p.read_text()) for p in sorted(BUILTIN_VEHICLES.glob("*.yaml"))]

FUZZ = settings(
    derandomize=True,
    deadline=2000,  # ms: a hang fails the example
    max_examples=150,
    database=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)


# --- the contract ------------------------------------------------------------------------------------


def _assert_clean(exc: ConfigError, *files: Path) -> None:
    text = str(exc)
    assert "\n" not in text and "\r" not in text, f"more than one line: {text!r}"
    assert any(text.startswith(f"{f}: ") for f in files), f"does not name the file: {text!r}"
    if exc.key is not None:
        assert f": {exc.key}: " in text, text


def _loads_or_refuses(path: Path, *files: Path) -> LoadedMission | None:
    try:
        lm = load_mission(path)
    except ConfigError as exc:
        _assert_clean(exc, path, *files)
        return None
    assert isinstance(lm, LoadedMission)
    return lm


def _cli_check(path: Path) -> None:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main(["check", str(path)])
    assert code in (0, 2), (code, err.getvalue())
    if code == 2:
        lines = err.getvalue().splitlines()
        assert len(lines) == 1 and lines[0].startswith("swarmctl: error: "), err.getvalue()
    else:
        assert err.getvalue() == "", err.getvalue()
    assert "Traceback" not in err.getvalue()


class Hang(Exception):
    """An example ran past its time limit."""


@contextlib.contextmanager
def _time_limit(seconds: float):
    """Interrupt a hang (hypothesis' deadline only measures an example once it has finished)."""

    def alarm(signum: int, frame: Any) -> None:
        raise Hang(f"still running after {seconds} s")

    old = signal.signal(signal.SIGALRM, alarm)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)


def _in_tmp(body: Callable[[Path], None]) -> None:
    with tempfile.TemporaryDirectory() as tmp, _time_limit(5.0):
        body(Path(tmp))


# --- values of every type ----------------------------------------------------------------------------

SPECIAL_FLOATS = [0.0, -0.0, 1e-320, -1e-320, 1e-300, 1e300, -1e300, 1.7976931348623157e308, -1e308,
                  math.nan, math.inf, -math.inf, 0.5, 3.14159, 1e6]
SPECIAL_INTS = [0, 1, -1, 2, 3, 4, 5, 1000, 4096, 4097, 65535, 65536, 2**31, 2**63, -(2**63), 10**30, 10**400]

scalars = st.one_of(
    st.none(),
    st.booleans(),
    st.sampled_from(SPECIAL_FLOATS),
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from(SPECIAL_INTS),
    st.integers(min_value=-(10**20), max_value=10**20),
    st.sampled_from(["", "ring", "circle", "custom", "generic_quad", "udpin:127.0.0.1:14540", "nan", ".inf",
                     "a\nb", "\t", "\x00", "\ufeff", "é", "x" * 5000, "../vehicles/crazyflie.yaml", "/dev/null"]),
    st.text(max_size=20),
)
values = st.recursive(
    scalars,
    lambda inner: st.lists(inner, max_size=5) | st.dictionaries(st.text(max_size=8), inner, max_size=4),
    max_leaves=12,
)


def _deep(depth: int, leaf: Any = 1) -> Any:
    node = leaf
    for i in range(depth):
        node = [node] if i % 2 else {"k": node}
    return node


# --- mutations of a valid document -------------------------------------------------------------------


def _paths(node: Any, prefix: tuple[Any, ...] = ()) -> list[tuple[Any, ...]]:
    out = [prefix]
    if isinstance(node, dict):
        for k, v in node.items():
            out += _paths(v, (*prefix, k))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            out += _paths(v, (*prefix, i))
    return out


def _get(doc: Any, path: tuple[Any, ...]) -> Any:
    for part in path:
        doc = doc[part]
    return doc


def _set(doc: dict[str, Any], path: tuple[Any, ...], value: Any) -> None:
    node = doc
    for part in path[:-1]:
        if isinstance(node, dict):
            node = node.setdefault(part, {})
        else:
            return
    if isinstance(node, dict):
        node[path[-1]] = value


def _positions(n: int) -> list[list[float]]:
    return [[3.0 * (i % 64), 3.0 * (i // 64)] for i in range(n)]


ALL_OPS = ("drop", "replace", "add", "resize", "count", "topology", "lists", "deep", "number", "number")


@st.composite
def mutated(draw: st.DrawFn, docs: list[dict[str, Any]], ops: tuple[str, ...] = ALL_OPS) -> dict[str, Any]:
    doc = copy.deepcopy(draw(st.sampled_from(docs)))
    for _ in range(draw(st.integers(1, 4))):
        paths = _paths(doc)[1:]
        op = draw(st.sampled_from(ops))
        if op in ("drop", "replace", "add", "resize") and not paths:
            op = "add"
        if op == "drop":
            path = draw(st.sampled_from(paths))
            parent = _get(doc, path[:-1])
            del parent[path[-1]]
        elif op == "replace":
            path = draw(st.sampled_from(paths))
            _get(doc, path[:-1])[path[-1]] = draw(values)
        elif op == "add":
            maps = [p for p in _paths(doc) if isinstance(_get(doc, p), dict)]
            where = _get(doc, draw(st.sampled_from(maps)))
            where[draw(st.sampled_from(["unknown", "kind", "count", "radius", "", "a b", "Name"]))] = draw(values)
        elif op == "number":  # a finite-looking field at an extreme: overflow in the derived checks?
            numbers = [p for p in paths if type(_get(doc, p)) in (int, float)]
            if numbers:
                path = draw(st.sampled_from(numbers))
                _get(doc, path[:-1])[path[-1]] = draw(st.sampled_from(SPECIAL_FLOATS + SPECIAL_INTS))
        elif op == "resize":
            lists = [p for p in paths if isinstance(_get(doc, p), list)]
            if lists:
                lst = _get(doc, draw(st.sampled_from(lists)))
                size = draw(st.sampled_from([0, 1, 2, 3, 5, 8]))
                lst[:] = [copy.deepcopy(lst[i % len(lst)]) for i in range(size)] if lst else [0.0] * size
        elif op == "count":
            n = draw(st.sampled_from([0, 1, 2, 3, 5, 8, 64, 1000, 4097, -1]))
            _set(doc, ("vehicles", "count"), n)
            if n >= 0 and draw(st.booleans()):  # consistent lengths, so the graph checks run too
                _set(doc, ("vehicles", "initial_positions"), _positions(n))
                if draw(st.booleans()):
                    _set(doc, ("formation", "coupling"), [1.0] * (n - 1) + [-1.0] if n else [])
        elif op == "topology":
            kind = draw(st.sampled_from(["ring", "complete", "circulant", "custom", "star", "", None, 3]))
            topo: dict[str, Any] = {"kind": kind}
            if draw(st.booleans()):
                topo["offsets"] = draw(st.sampled_from([[], [0], [1], [1, 2], [2], [3], [1.5], [-1], ["1"],
                                                        [4], [1000], [2**63], [10**30]]))
            if draw(st.booleans()):
                n = draw(st.sampled_from([0, 1, 2, 4, 5]))
                w = draw(st.sampled_from([0, 1, 1.0, -1, 0.5, 2, math.nan]))
                topo["adjacency"] = [[0 if i == j else w for j in range(n)] for i in range(n)]
                if n and draw(st.booleans()):
                    topo["adjacency"][0] = topo["adjacency"][0][:-1]
            _set(doc, ("topology",), topo)
        elif op == "lists":
            key = draw(st.sampled_from([("world", "occlusions"), ("world", "obstacles"), ("vehicles", "links"),
                                        ("formation", "coupling"), ("vehicles", "altitude")]))
            size = draw(st.sampled_from([0, 1, 3, 4, 5]))
            item = {
                "occlusions": {"vehicles": [1], "start": 1.0, "end": 2.0},
                "obstacles": {"center": [0.0, 0.0], "radius": 1.0},
                "links": {"id": 1, "url": "udpin:127.0.0.1:14540"},
                "coupling": 1.0,
                "altitude": 2.0,
            }[key[1]]
            items = [copy.deepcopy(item) for _ in range(size)]
            for i, it in enumerate(items):
                if isinstance(it, dict) and "id" in it:
                    it["id"] = i + 1
                    it["url"] = f"udpin:127.0.0.1:{14540 + i}"
            _set(doc, key, items)
        else:  # deep
            path = draw(st.sampled_from(paths or [("extra",)]))
            _set(doc, path, _deep(draw(st.sampled_from([3, 10, 40, 200]))))
    return doc


# --- structured fuzzing ------------------------------------------------------------------------------


def _check_doc(doc: dict, check) -> None:
    """Write ``doc`` as a mission file in a fresh directory (with the shipped profiles) and ``check`` it."""

    def body(tmp: Path) -> None:
        path = tmp / "m.yaml"
        path.write_text(yaml.safe_dump(doc))
        check(path)

    _in_tmp(body)


@FUZZ
@given(doc=mutated(MISSION_DOCS))
def test_mutated_mission_loads_or_is_one_line(doc):
    _check_doc(doc, _loads_or_refuses)


@settings(FUZZ, max_examples=100)
@given(doc=mutated(MISSION_DOCS, ops=("number",)))
def test_extreme_numbers_load_or_are_one_line(doc):
    """Only numbers changed, to extremes (1e300, 1e-320, 2**63...): the types stay right, so the cross-checks
    of mission.consistency (the graph, Theorem 2, the circle radius) run on them. With this seed it does not
    reach the overflows pinned below (they need one exact field at one exact extreme)."""

    _check_doc(doc, _loads_or_refuses)


# Found while fuzzing (probes of extreme numbers), each a crash before mission.py bounded its numbers:
#  - period: 1e300 -> OverflowError in core.graph.theorem2 (period_s**2): period <= 10 s, duration <= 1e7 s;
#  - topology.offsets: [10**30] -> OverflowError in core.graph.circulant: offsets < vehicles.count;
#  - a circle with |initial_position - center| overflowing (1e308 and -1e308), or weights of 1e308 ->
#    numpy overflow warnings: coordinates |x| <= 1e6 m, topology weights <= 1e3.
ONCE_CRASHED = [
    {"period": 1e300},
    {"topology": {"kind": "circulant", "offsets": [10**30]}},
    {"target": {"initial_position": [1e308, 0],
                "motion": {"kind": "circle", "center": [-1e308, 0], "radius": 1, "speed": 1}}},
    {"topology": {"kind": "ring", "weight": 1e308, "target_weight": 1e308}},
]


@pytest.mark.parametrize("change", ONCE_CRASHED, ids=["period", "offsets", "circle", "weights"])
def test_extremes_that_once_crashed_are_refused_in_one_line(change):
    doc = copy.deepcopy(MISSION_DOCS[[d["name"] for d in MISSION_DOCS].index("track-constant")])
    doc.update(change)

    _check_doc(doc, _loads_or_refuses)


@settings(FUZZ, max_examples=40)
@given(doc=mutated(MISSION_DOCS))
def test_mutated_mission_cli_check_exits_0_or_2(doc):
    _check_doc(doc, _cli_check)


@settings(FUZZ, max_examples=100)
@given(profile=mutated(PROFILE_DOCS), mission=st.sampled_from(MISSION_DOCS))
def test_mutated_profile_loads_or_is_one_line(profile, mission):
    def body(tmp: Path) -> None:
        (tmp / "vehicles").mkdir()
        prof = tmp / "vehicles" / "fuzzed.yaml"
        prof.write_text(yaml.safe_dump(profile))
        doc = copy.deepcopy(mission)
        doc["vehicles"]["profile"] = "fuzzed"
        path = tmp / "m.yaml"
        path.write_text(yaml.safe_dump(doc))
        _loads_or_refuses(path, prof)
        try:
            load_profile(prof)
        except ConfigError as exc:
            _assert_clean(exc, prof)

    _in_tmp(body)


def _keypath(path: tuple[Any, ...]) -> str:
    return "".join(f"[{p}]" if isinstance(p, int) else ("." if i else "") + p for i, p in enumerate(path))


@settings(FUZZ, max_examples=60)
@given(data=st.data())
def test_one_mistake_is_reported_at_its_key(data):
    """A single unknown key, or a scalar replaced by a mapping, is reported at that key."""
    doc = copy.deepcopy(data.draw(st.sampled_from(MISSION_DOCS)))
    leaves = [p for p in _paths(doc)[1:] if not isinstance(_get(doc, p), (dict, list)) and isinstance(p[-1], str)]
    path = data.draw(st.sampled_from(leaves))
    if data.draw(st.booleans()):
        _get(doc, path[:-1])["surprise"] = 1
        want = _keypath((*path[:-1], "surprise"))
    else:
        _get(doc, path[:-1])[path[-1]] = {"surprise": 1}
        want = _keypath(path)
        if path == ("target", "motion", "kind"):
            want = "target.motion"  # the discriminator: "target.motion: unknown kind ..."
    with tempfile.TemporaryDirectory() as tmp:
        p = Path(tmp) / "m.yaml"
        p.write_text(yaml.safe_dump(doc))
        with pytest.raises(ConfigError) as err:
            load_mission(p)
    _assert_clean(err.value, p)
    assert err.value.key == want, str(err.value)


# --- raw fuzzing -------------------------------------------------------------------------------------


def _laughs(levels: int) -> str:
    lines = ["a0: &a0 [lol, lol, lol, lol, lol, lol, lol, lol, lol]"]
    lines += [f"a{i}: &a{i} [{', '.join([f'*a{i - 1}'] * 9)}]" for i in range(1, levels)]
    return "\n".join(lines) + "\n"


TRACK = (MISSIONS / "track.yaml").read_text()
HOSTILE = [
    _laughs(10),  # ~3.5e9 values
    TRACK.replace("  initial_positions: [[1, -3], [-3, 1], [-1, 2], [-2, -1]]", "  initial_positions: *a9")
    .replace("name: track-constant", _laughs(10).rstrip() + "\nname: track-constant"),
    TRACK + "formation: &f {radius: *f}\n",
    "a: &a [*a]\n",
    "&a [*a, *a]\n",
    "a: !!python/object/apply:os.system [echo hi]\n",
    "a: !!python/name:os.system\n",
    "a: !custom 3\n",
    "duration: !!float abc\n",
    "duration: !!int 1.5x\n",
    "seed: 2024-13-45\n",
    "seed: !!timestamp nope\n",
    "name: !!binary '%%%'\n",
    "x: !!set {a, b}\nname: n\n",
    "x: !!omap [a, b]\n",
    "? [1, 2]\n: x\n",
    "? {a: 1}\n: x\n",
    "1: a\n2: b\n",
    "null: a\n",
    "<<: {name: a}\n",
    "name: a\nname: b\n",
    "name: a\n\tseed: 1\n",
    "\ufeff" + TRACK,
    "\ufeff\ufeff" + TRACK,
    "[" * 100_000,
    "[" * 500 + "]" * 500,
    "{a: " * 500 + "1" + "}" * 500,
    "- " * 2000 + "1\n",
    "name: " + "x" * 1_000_000 + "\n",
    "x" * 1_000_000,
    "--- a\n--- b\n",
    "---\n...\n",
    "%YAML 1.1\n%YAML 1.1\n--- a\n",
    "%TAG ! tag:x,2000:\n--- !a b\n",
    "*unknown\n",
    "a: &x 1\nb: &x 2\n",
    "- 1\n- 2\n",
    "just text\n",
    "42\n",
    "'\\x00'\n",
    "\"\\ud800\"\n",
    "name: \"a\\nb\"\n\"c\\nd\": 1\n",
    TRACK + "\"bad\\nkey\": 1\n",
    TRACK.replace("count: 4", "count: 4\n  count: 5"),
    TRACK.replace("period: 0.1 ", "period: .nan "),
    TRACK.replace("duration: 150", "duration: 1e400"),
    TRACK.replace("duration: 150", "duration: " + "9" * 5000),
    TRACK.replace("seed: 1", "seed: 0x" + "f" * 5000),
    TRACK.replace("seed: 1", "seed: 1_0"),
    TRACK.replace("seed: 1", "seed: 0o777"),
    TRACK.replace("seed: 1", "seed: 1:30:00"),
]
HOSTILE_BYTES = [
    b"\xff\xfe\x00n\x00a\x00m\x00e",
    b"name: \xe9t\xe9\n",
    b"\x80\x81\x82",
    b"\xef\xbb\xbf" + TRACK.encode(),
    TRACK.encode("utf-16"),
    b"\x00" * 100,
]


def _raw_contract(content: bytes, as_profile: bool) -> None:
    def body(tmp: Path) -> None:
        if as_profile:
            (tmp / "vehicles").mkdir()
            prof = tmp / "vehicles" / "fuzzed.yaml"
            prof.write_bytes(content)
            path = tmp / "m.yaml"
            path.write_text(TRACK.replace("profile: generic_quad", "profile: fuzzed"))
            _loads_or_refuses(path, prof)
            try:
                load_profile(prof)
            except ConfigError as exc:
                _assert_clean(exc, prof)
        else:
            path = tmp / "m.yaml"
            path.write_bytes(content)
            _loads_or_refuses(path)

    _in_tmp(body)


@pytest.mark.parametrize("as_profile", [False, True], ids=["mission", "profile"])
@pytest.mark.parametrize("content", [t.encode() for t in HOSTILE] + HOSTILE_BYTES)
def test_hostile_yaml_is_one_line(content, as_profile):
    _raw_contract(content, as_profile)


yaml_ish = st.lists(
    st.sampled_from(list("ab1.-:[]{},&*!|>'\"#%@`?\\ \t\n") + ["\ufeff", "\x00", "é", "!!", "<<", "---", "&a ", "*a"]),
    max_size=60,
).map("".join)


@settings(FUZZ, max_examples=200)
@given(content=st.one_of(st.binary(max_size=200), st.text(max_size=200).map(str.encode), yaml_ish.map(str.encode),
                         st.tuples(st.sampled_from(MISSION_DOCS), yaml_ish).map(
                             lambda t: (yaml.safe_dump(t[0]) + t[1]).encode())),
       as_profile=st.booleans())
def test_random_content_is_one_line(content, as_profile):
    _raw_contract(content, as_profile)


@settings(FUZZ, max_examples=30)
@given(content=st.one_of(st.binary(max_size=100), yaml_ish.map(str.encode)))
def test_random_content_cli_check_exits_2(content):
    def body(tmp: Path) -> None:
        path = tmp / "m.yaml"
        path.write_bytes(content)
        _cli_check(path)

    _in_tmp(body)
