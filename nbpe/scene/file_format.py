"""Scene files: read a TOML or JSON scene file into a :class:`~nbpe.scene.Scene` and write
one back (dict, TOML); the schema is in :mod:`nbpe.scene`."""

from __future__ import annotations

import dataclasses
import json
import os
import pathlib
import tomllib
from collections.abc import Mapping, Sequence
from typing import Any

from nbpe.scene.description import (
    CameraSpec,
    Scene,
    SceneError,
    TableSpec,
    _object_from_dict,
    _resolve_mesh_path,
)

_SUBS = {"table": TableSpec, "camera": CameraSpec}


def scene_from_dict(data: Mapping[str, Any], *, base_dir: str | os.PathLike | None = None,
                    source: str = "scene") -> Scene:
    """A :class:`Scene` from a (parsed) scene file; see :mod:`nbpe.scene` for the schema.

    Args:
      data: the parsed mapping.
      base_dir: folder that a relative ``object`` mesh path is relative to (default: cwd).
      source: name used in error messages (e.g. the file name).
    """
    if not isinstance(data, Mapping):
        raise SceneError(f"{source}: expected a table of scene keys at the top level")
    known = {f.name for f in dataclasses.fields(Scene)}
    kwargs: dict[str, Any] = {}
    for key, value in data.items():
        if key not in known:
            raise SceneError(f"{source}: unknown scene key {key!r} (known: "
                             f"{', '.join(sorted(known))})")
        if key in _SUBS:
            cls = _SUBS[key]
            if not isinstance(value, Mapping):
                raise SceneError(f"{source}: scene key {key!r} must be a table of keys")
            sub_known = {f.name for f in dataclasses.fields(cls)}
            for sub in value:
                if sub not in sub_known:
                    raise SceneError(f"{source}: unknown scene key '{key}.{sub}' (known: "
                                     f"{', '.join(sorted(sub_known))})")
            try:
                value = cls(**value)
            except SceneError as exc:
                raise SceneError(f"{source}: {exc}") from exc
        elif key == "objects":
            if isinstance(value, str | bytes | Mapping) or not isinstance(value, Sequence) \
                    or not value:
                raise SceneError(f"{source}: scene key 'objects' must be a non-empty list of "
                                 "tables ([[objects]])")
            single = sorted(k for k in ("object", "mass", "scale", "repair", "object_pose")
                            if k in data)
            if single:
                raise SceneError(f"{source}: scene keys {single} and 'objects' both given; "
                                 "list every object under [[objects]] instead")
            value = tuple(_object_from_dict(v, base_dir, source) for v in value)
        kwargs[key] = value
    _resolve_mesh_path(kwargs, base_dir)
    try:
        return Scene(**kwargs)
    except SceneError as exc:
        raise SceneError(f"{source}: {exc}") from exc


def load_scene(path: str | os.PathLike) -> Scene:
    """Read a scene file (``.toml`` or ``.json``); see :mod:`nbpe.scene` for the schema."""
    path = pathlib.Path(path)
    if not path.is_file():
        raise SceneError(f"scene file {str(path)!r}: file not found")
    suffix = path.suffix.lower()
    try:
        if suffix == ".toml":
            data = tomllib.loads(path.read_text(encoding="utf-8"))
        elif suffix == ".json":
            data = json.loads(path.read_text(encoding="utf-8"))
        else:
            raise SceneError(f"scene file {str(path)!r}: unsupported type {suffix!r} "
                             "(use .toml or .json)")
    except (tomllib.TOMLDecodeError, json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise SceneError(f"scene file {str(path)!r}: cannot parse ({exc})") from exc
    return scene_from_dict(data, base_dir=path.parent, source=f"scene file {str(path)!r}")


def scene_to_dict(scene: Scene) -> dict[str, Any]:
    """Plain dict (lists, numbers, strings; ``mass`` omitted when None, ``repair`` when false) that
    :func:`scene_from_dict` / :func:`load_scene` turn back into an equal scene."""

    def plain(obj: Any, skip: tuple[str, ...] = ()) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for fld in dataclasses.fields(obj):
            value = getattr(obj, fld.name)
            if value is None or fld.name in skip or (fld.name == "repair" and not value):
                continue
            if dataclasses.is_dataclass(value):
                value = plain(value)
            elif isinstance(value, tuple) and value and dataclasses.is_dataclass(value[0]):
                value = [plain(v) for v in value]
            elif isinstance(value, tuple):
                value = list(value)
            out[fld.name] = value
        return out

    if scene.objects:
        return plain(scene, skip=("object", "mass", "scale", "repair", "object_pose"))
    return plain(scene, skip=("objects",))


def scene_to_toml(scene: Scene) -> str:
    """TOML text of :func:`scene_to_dict` (``tomllib`` reads but does not write TOML)."""

    def val(v: Any) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, int | float):
            return repr(v)
        if isinstance(v, str):
            return json.dumps(v)  # a JSON string is a valid TOML basic string
        return "[" + ", ".join(val(x) for x in v) + "]"

    data = scene_to_dict(scene)
    objects = data.pop("objects", [])
    lines = [f"{k} = {val(v)}" for k, v in data.items() if not isinstance(v, dict)]
    for k, v in data.items():
        if isinstance(v, dict):
            lines += ["", f"[{k}]"] + [f"{kk} = {val(vv)}" for kk, vv in v.items()]
    for o in objects:
        lines += ["", "[[objects]]"] + [f"{kk} = {val(vv)}" for kk, vv in o.items()]
    return "\n".join(lines) + "\n"
