"""Generate, cache and load the pymavlink module of the swarmctl dialect (``swarm.xml``).

The Python module is generated with pymavlink's mavgen at first use into a per-user cache directory
(``$SWARMCTL_CACHE_DIR``, else ``$XDG_CACHE_HOME/swarmctl``, else ``~/.cache/swarmctl``), keyed by a
hash of the XML files and the pymavlink version, so no generated file is ever committed and nothing is
written into the pymavlink installation. Generation happens in a private temporary directory that is
renamed into place, so parallel processes never see a half-written module.

The loaded module is registered as ``pymavlink.dialects.v20.swarmctl``; that is where
``pymavlink.mavutil`` looks for a dialect, so ``mavutil.mavlink_connection(url, dialect="swarmctl")``
works without mavutil trying to run mavgen into its own install directory.
"""

from __future__ import annotations

import contextlib
import hashlib
import importlib.metadata
import importlib.util
import io
import os
import shutil
import sys
import tempfile
import threading
import xml.etree.ElementTree as ET
from pathlib import Path
from types import ModuleType
from typing import Any

os.environ.setdefault("MAVLINK20", "1")

DIALECT_NAME = "swarmctl"
"""Name under which the module is registered (``pymavlink.dialects.v20.swarmctl``)."""

MSG_ID_UWB_RANGE = 59010
MSG_ID_TARGET_DETECTION = 59011
MSG_ID_SWARM_STEP = 59012
MSG_ID_SWARM_STEP_ACK = 59013
MSG_ID_AGENT_STATE = 59014
MSG_ID_AGENT_PHASES = 59015
MSG_ID_AGENT_READY = 59016
MSG_ID_UWB_RANGE_SET = 59020

# Bump when the way the module is generated changes, so old cache entries are not reused.
_GENERATOR_REVISION = "1"

_lock = threading.Lock()
_module: ModuleType | None = None


def xml_path() -> Path:
    """Path of the dialect's XML definition (``swarm.xml`` next to this file)."""
    return Path(__file__).with_name("swarm.xml")


def cache_dir() -> Path:
    """Directory holding generated dialect modules for this user."""
    override = os.environ.get("SWARMCTL_CACHE_DIR")
    if override:
        return Path(override)
    xdg = os.environ.get("XDG_CACHE_HOME")
    base = Path(xdg) if xdg else Path.home() / ".cache"
    return base / "swarmctl"


def _pymavlink_xml_dir() -> Path:
    import pymavlink.dialects.v20 as v20  # the directory ships common.xml, standard.xml, minimal.xml

    return Path(v20.__file__).parent


def _include_names(path: Path) -> list[str]:
    root = ET.parse(path).getroot()
    return [(inc.text or "").strip() for inc in root.findall("include")]


def _resolve_include(name: str, including: Path) -> Path:
    for folder in (including.parent, _pymavlink_xml_dir()):
        candidate = folder / name
        if candidate.is_file():
            return candidate
    raise FileNotFoundError(f"MAVLink include {name!r} of {including} not found")


def _xml_closure(root: Path) -> list[Path]:
    """The root XML and every file it includes, transitively, root first, each once."""
    order: list[Path] = []
    seen: set[Path] = set()
    pending = [root]
    while pending:
        path = pending.pop(0)
        if path in seen:
            continue
        seen.add(path)
        order.append(path)
        pending.extend(_resolve_include(name, path) for name in _include_names(path))
    return order


def _cache_key(files: list[Path]) -> str:
    digest = hashlib.sha256()
    digest.update(f"rev={_GENERATOR_REVISION};pymavlink={importlib.metadata.version('pymavlink')};".encode())
    for path in files:
        digest.update(path.name.encode() + b"\0" + path.read_bytes() + b"\0")
    return digest.hexdigest()[:20]


def _generate(files: list[Path], target_dir: Path) -> None:
    """Run mavgen for the dialect into ``target_dir/<DIALECT_NAME>.py`` (atomically)."""
    from pymavlink.generator import mavgen, mavparse

    target_dir.parent.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix=".gen-", dir=target_dir.parent))
    try:
        # mavgen resolves includes relative to the including file, so put the whole closure side by side.
        for path in files:
            shutil.copyfile(path, work / path.name)
        out_dir = work / "out"
        out_dir.mkdir()
        try:
            import lxml  # noqa: F401  (mavgen validates against the schema only with lxml)

            validate = True
        except ImportError:
            validate = False
        opts = mavgen.Opts(
            str(out_dir / f"{DIALECT_NAME}.py"),
            wire_protocol=mavparse.PROTOCOL_2_0,
            language="Python3",
            validate=validate,
        )
        log = io.StringIO()
        try:
            with contextlib.redirect_stdout(log), contextlib.redirect_stderr(log):
                ok = mavgen.mavgen(opts, [str(work / files[0].name)])
        except SystemExit as exc:  # mavgen calls exit() on some errors
            raise RuntimeError(f"mavgen failed for {files[0]}:\n{log.getvalue()}") from exc
        if not ok or not (out_dir / f"{DIALECT_NAME}.py").is_file():
            raise RuntimeError(f"mavgen failed for {files[0]}:\n{log.getvalue()}")
        try:
            os.rename(out_dir, target_dir)
        except OSError:
            # Another process finished first; its module is identical (same key), use that one.
            if not (target_dir / f"{DIALECT_NAME}.py").is_file():
                raise
    finally:
        shutil.rmtree(work, ignore_errors=True)


def module_path() -> Path:
    """Path of the generated module for the current XML and pymavlink (generating it if needed)."""
    files = _xml_closure(xml_path())
    target = cache_dir() / "mavlink" / _cache_key(files)
    module_file = target / f"{DIALECT_NAME}.py"
    if not module_file.is_file():
        _generate(files, target)
    return module_file


def load() -> ModuleType:
    """Return the generated pymavlink module of the dialect, registered under pymavlink.dialects.v20."""
    global _module
    with _lock:
        if _module is not None:
            return _module
        import pymavlink.dialects.v20 as v20

        qualname = f"pymavlink.dialects.v20.{DIALECT_NAME}"
        spec = importlib.util.spec_from_file_location(qualname, module_path())
        if spec is None or spec.loader is None:
            raise ImportError(f"cannot load the generated dialect from {module_path()}")
        module = importlib.util.module_from_spec(spec)
        sys.modules[qualname] = module
        try:
            spec.loader.exec_module(module)
        except BaseException:
            del sys.modules[qualname]
            raise
        setattr(v20, DIALECT_NAME, module)
        _module = module
        return module


def mavlink_connection(url: str, **kwargs: Any) -> Any:
    """``pymavlink.mavutil.mavlink_connection`` using this dialect (MAVLink 2).

    Note that mavutil's dialect is global to the process: after this call every mavutil connection
    decodes with the swarmctl dialect (a superset of common.xml).
    """
    load()
    from pymavlink import mavutil

    kwargs.setdefault("dialect", DIALECT_NAME)
    return mavutil.mavlink_connection(url, **kwargs)


def flattened_xml(include_base: bool = True) -> str:
    """A self-contained XML (no ``<include>``) of the dialect, for MAVSDK ``MavlinkDirect.load_custom_xml``.

    The enums and messages of every included file (common.xml and below) are merged in, so the
    document describes the whole dialect. MAVSDK already knows common.xml, so
    ``include_base=False`` (only the swarmctl definitions, a few kB instead of ~700 kB) is enough
    for it too; both load in MAVSDK 4.1.
    """
    files = _xml_closure(xml_path())
    used = files if include_base else files[:1]
    out = ET.Element("mavlink")
    root = ET.parse(files[0]).getroot()
    for tag in ("version", "dialect"):
        node = root.find(tag)
        if node is not None:
            ET.SubElement(out, tag).text = node.text
    enums_out = ET.SubElement(out, "enums")
    messages_out = ET.SubElement(out, "messages")
    enums_by_name: dict[str, ET.Element] = {}
    message_ids: set[str] = set()
    # Included files first, so a dialect's enum extensions append to the base definition.
    for path in reversed(used):
        doc = ET.parse(path).getroot()
        for enum in doc.iterfind("enums/enum"):
            name = enum.get("name", "")
            if name in enums_by_name:
                known = {e.get("name") for e in enums_by_name[name].iterfind("entry")}
                for entry in enum.iterfind("entry"):
                    if entry.get("name") not in known:
                        enums_by_name[name].append(entry)
            else:
                enums_by_name[name] = enum
                enums_out.append(enum)
        for message in doc.iterfind("messages/message"):
            if message.get("id") not in message_ids:
                message_ids.add(message.get("id", ""))
                messages_out.append(message)
    ET.indent(out)
    return '<?xml version="1.0"?>\n' + ET.tostring(out, encoding="unicode") + "\n"
