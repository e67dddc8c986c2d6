"""A loop's state on disk: the folder ``nbpe estimate`` writes and ``nbpe plan`` / ``nbpe
update`` read and advance, one step at a time, with a real robot in between.

Layout (format version :data:`FORMAT_VERSION`)::

    state.json       the commit record: format and version, step counter, fingerprint, the
                     scene, configuration and seed, the table frame, the current belief file
                     and its SHA-256, the pending plan (if any) and the history of steps
    belief-<k>.npz   the belief after step k: poses [H, 7], log_w [H], log_odds [G]
    plan-<k>.json    the action planned at step k, as a robot driver reads it
    plan-<k>.npz     the same action as the planner holds it, and each hypothesis' predicted
                     stop waypoint [H] (what ``update`` needs besides the outcome); kept
                     after its update, whose history record names it (the turn search
                     replays every executed action)
    view.npz         the table-frame depth view the prior came from: origin [3], points
                     [N, 3], normals [N, 3], valid [N] (the turn search's eq. 1 term)

Crash safety: every file is written atomically (:mod:`nbpe.io`: temporary sibling, fsync,
rename), data files are written under new names, and ``state.json`` is replaced last. It is
the commit point: an update interrupted at any moment leaves the previous ``state.json`` and
every file it names intact (at worst an orphaned new data file, overwritten on the retry).

Validation on load: the format name and version, the fingerprint (a SHA-256 over the scene,
the configuration and the seed, so a hand-edited or mixed-up record is refused), the data
files' SHA-256 and the arrays' shapes against the configuration. A plan carries an id (its
step and a hash of its action); an outcome must quote the pending plan's id, so a stale
outcome (of an earlier plan, or of another state folder) is refused.

Frames: nbpe computes in the *table frame* (the table top is the plane z = 0, z up), as its
scenes do. ``world_from_table`` (a pose ``[7]``) maps it to the user's world (robot) frame;
it is the identity when the measured cloud's table already is z = 0.
"""

from __future__ import annotations

import dataclasses
import hashlib
import io as _io
import json
import pathlib
import typing
from typing import Any

import numpy as np

from nbpe import io as nbpe_io
from nbpe.limits import InputError

FORMAT = "nbpe-state"
FORMAT_VERSION = 1
STATE_FILE = "state.json"
VIEW_FILE = "view.npz"


class StateError(InputError):
    """A state folder, plan or outcome that cannot be used; the message names it and the fix."""


# ------------------------------------------------------------------ configuration <-> JSON


def config_to_dict(config: Any) -> dict[str, Any]:
    """A (nested) frozen dataclass configuration as plain JSON values (tuples become lists)."""
    return json.loads(nbpe_io.to_json(dataclasses.asdict(config), indent=None))


def config_from_dict(cls: type, data: dict[str, Any]) -> Any:
    """Inverse of :func:`config_to_dict` for the dataclass ``cls``: nested dataclass fields
    are rebuilt from their type, lists become tuples (the configurations are hashable)."""
    if not isinstance(data, dict):
        raise StateError(f"configuration {cls.__name__}: expected an object, got "
                         f"{type(data).__name__}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise StateError(f"configuration {cls.__name__}: unknown keys {unknown}")
    kwargs: dict[str, Any] = {}
    for name, value in data.items():
        cls_of = _dataclass_of(hints.get(name))
        if cls_of is not None and isinstance(value, dict):
            kwargs[name] = config_from_dict(cls_of, value)
        else:
            kwargs[name] = _tuples(value)
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as exc:
        raise StateError(f"configuration {cls.__name__}: {exc}") from exc


def _dataclass_of(hint: Any) -> type | None:
    """The dataclass a field's type names: itself, or the one of an optional/union type."""
    if isinstance(hint, type) and dataclasses.is_dataclass(hint):
        return hint
    for arg in typing.get_args(hint):
        if isinstance(arg, type) and dataclasses.is_dataclass(arg):
            return arg
    return None


def _tuples(value: Any) -> Any:
    if isinstance(value, list):
        return tuple(_tuples(v) for v in value)
    return value


def fingerprint(scene_dict: dict[str, Any], config_dict: dict[str, Any], seed: int) -> str:
    """SHA-256 (hex) of the canonical JSON of what fixes a loop: scene, configuration, seed."""
    text = json.dumps({"scene": scene_dict, "config": config_dict, "seed": int(seed)},
                      sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


# ------------------------------------------------------------------ the record


@dataclasses.dataclass(frozen=True)
class SavedState:
    """One committed state of a folder (what ``state.json`` and its belief file hold).

    Attributes:
      folder: the state folder.
      meta: the parsed ``state.json``.
      poses: ``[H, 7]`` hypotheses (table frame, position m + wxyz quaternion).
      log_w: ``[H]`` normalised log-weights (pruned: ``-inf``).
      log_odds: ``[G]`` the occupancy grid.
    """

    folder: pathlib.Path
    meta: dict[str, Any]
    poses: np.ndarray
    log_w: np.ndarray
    log_odds: np.ndarray

    @property
    def step(self) -> int:
        """Actions folded in so far."""
        return int(self.meta["step"])

    @property
    def seed(self) -> int:
        return int(self.meta["seed"])

    @property
    def pending_plan(self) -> dict[str, Any] | None:
        """``{"id", "step", "json", "npz", "json_sha256", "npz_sha256"}`` of the plan that
        awaits its outcome, or None."""
        return self.meta.get("pending_plan")

    @property
    def world_from_table(self) -> np.ndarray:
        """``[7]`` pose of the table frame in the user's world frame."""
        return np.asarray(self.meta["world_from_table"], np.float64)

    def scene(self) -> Any:
        """The scene (``nbpe.scene.Scene``) the state was made for."""
        from nbpe import scene as scene_mod

        try:
            return scene_mod.scene_from_dict(self.meta["scene"])
        except ValueError as exc:
            raise StateError(f"state folder {str(self.folder)!r}: its scene is invalid "
                             f"({exc})") from exc

    def config(self) -> Any:
        """The episode configuration (``nbpe.EpisodeConfig``)."""
        from nbpe.episode import EpisodeConfig

        return config_from_dict(EpisodeConfig, self.meta["config"])


def _sha256(path: pathlib.Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _npz_bytes(**arrays: np.ndarray) -> bytes:
    buf = _io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


def _write_npz(path: pathlib.Path, **arrays: np.ndarray) -> str:
    data = _npz_bytes(**arrays)
    nbpe_io.atomic_write_bytes(path, data)
    return hashlib.sha256(data).hexdigest()


def _belief_name(step: int) -> str:
    return f"belief-{step:04d}.npz"


def create(folder: str | pathlib.Path, *, scene_dict: dict[str, Any],
           config_dict: dict[str, Any], seed: int, world_from_table: Any, poses: Any,
           log_w: Any, log_odds: Any, estimate: dict[str, Any],
           view: dict[str, np.ndarray] | None = None) -> SavedState:
    """Write a new state folder at step 0 (the prior belief). ``folder`` must not already
    hold a state (``StateError``); ``estimate`` is stored as given (best pose, spread, input
    summary); ``view``: the table-frame depth view's arrays (``origin``, ``points``,
    ``normals``, ``valid``), kept as ``view.npz`` for the turn search's eq. 1 term
    (:func:`load_view`)."""
    folder = pathlib.Path(folder)
    if (folder / STATE_FILE).exists():
        raise StateError(f"state folder {str(folder)!r}: already holds a state "
                         f"({STATE_FILE}); give a new or empty folder")
    if folder.exists() and not folder.is_dir():
        raise StateError(f"state folder {str(folder)!r}: is a file; give a folder")
    name = _belief_name(0)
    digest = _write_npz(folder / name, poses=np.asarray(poses, np.float32),
                        log_w=np.asarray(log_w, np.float32),
                        log_odds=np.asarray(log_odds, np.float32))
    meta = {
        "format": FORMAT, "version": FORMAT_VERSION, "step": 0,
        "fingerprint": fingerprint(scene_dict, config_dict, seed),
        "seed": int(seed), "scene": scene_dict, "config": config_dict,
        "world_from_table": [float(v) for v in np.asarray(world_from_table, np.float64)],
        "belief": {"file": name, "sha256": digest},
        "pending_plan": None, "estimate": estimate, "history": [],
    }
    if view is not None:
        meta["view"] = {"file": VIEW_FILE, "sha256": _write_npz(folder / VIEW_FILE, **view)}
    nbpe_io.atomic_write_json(folder / STATE_FILE, meta)
    return load(folder)


def load(folder: str | pathlib.Path) -> SavedState:
    """Read and validate the committed state of ``folder`` (see the module docstring)."""
    folder = pathlib.Path(folder)
    where = f"state folder {str(folder)!r}"
    path = folder / STATE_FILE
    if not path.is_file():
        raise StateError(f"{where}: no {STATE_FILE}; create one with 'nbpe estimate'")
    try:
        meta = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise StateError(f"{where}: {STATE_FILE} is unreadable ({exc})") from exc
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise StateError(f"{where}: {STATE_FILE} is not an nbpe state")
    if meta.get("version") != FORMAT_VERSION:
        raise StateError(f"{where}: format version {meta.get('version')!r}, this nbpe reads "
                         f"version {FORMAT_VERSION}; re-create it with 'nbpe estimate'")
    for key in ("step", "fingerprint", "seed", "scene", "config", "world_from_table",
                "belief", "history"):
        if key not in meta:
            raise StateError(f"{where}: {STATE_FILE} lacks {key!r}")
    if fingerprint(meta["scene"], meta["config"], meta["seed"]) != meta["fingerprint"]:
        raise StateError(f"{where}: the scene, configuration or seed in {STATE_FILE} do not "
                         "match its fingerprint (edited by hand?); re-create the state")
    arrays = _read_checked(folder, meta["belief"], where)
    poses, log_w, log_odds = arrays["poses"], arrays["log_w"], arrays["log_odds"]
    h = int(meta["config"]["n_hypotheses"])
    if poses.shape != (h, 7) or log_w.shape != (h,) or log_odds.ndim != 1:
        raise StateError(f"{where}: belief arrays have shapes {poses.shape}, {log_w.shape}, "
                         f"{log_odds.shape}; the configuration has H = {h}")
    return SavedState(folder=folder, meta=meta, poses=poses, log_w=log_w, log_odds=log_odds)


def load_view(saved: SavedState) -> dict[str, np.ndarray] | None:
    """The table-frame view's arrays the state was estimated from (``create``'s ``view``),
    checked against their SHA-256; ``None`` for a state written without them."""
    entry = saved.meta.get("view")
    if entry is None:
        return None
    return _read_checked(saved.folder, entry, f"state folder {str(saved.folder)!r}")


def load_executed_plan(saved: SavedState, record: dict[str, Any]) -> dict[str, np.ndarray]:
    """The arrays of the plan that a history ``record`` answered (``plan-<k>.npz``, kept
    after its update), checked against the SHA-256 the record holds."""
    where = f"state folder {str(saved.folder)!r}, step {record.get('step')!r}"
    if "plan_npz" not in record:
        raise StateError(f"{where}: the history record does not name its plan's arrays "
                         "(written by an older nbpe)")
    return _read_checked(saved.folder, {"file": record["plan_npz"],
                                        "sha256": record["plan_npz_sha256"]}, where)


def _read_checked(folder: pathlib.Path, entry: dict[str, Any], where: str
                  ) -> dict[str, np.ndarray]:
    path = folder / str(entry["file"])
    if not path.is_file():
        raise StateError(f"{where}: {entry['file']} is missing")
    if _sha256(path) != entry["sha256"]:
        raise StateError(f"{where}: {entry['file']} does not match the SHA-256 in "
                         f"{STATE_FILE} (changed or damaged)")
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def save_plan(saved: SavedState, plan_doc: dict[str, Any], arrays: dict[str, np.ndarray]
              ) -> SavedState:
    """Commit a plan for the next step: ``plan-<k>.json`` (``plan_doc``, which must hold
    ``"plan_id"``), ``plan-<k>.npz`` (``arrays``), then ``state.json`` naming them. A plan
    already pending is replaced (its outcome will be refused as stale)."""
    k = saved.step
    json_name, npz_name = f"plan-{k:04d}.json", f"plan-{k:04d}.npz"
    npz_sha = _write_npz(saved.folder / npz_name, **arrays)
    text = nbpe_io.to_json(plan_doc) + "\n"
    nbpe_io.atomic_write_text(saved.folder / json_name, text)
    meta = dict(saved.meta)
    meta["pending_plan"] = {"id": plan_doc["plan_id"], "step": k, "json": json_name,
                            "npz": npz_name, "npz_sha256": npz_sha,
                            "json_sha256": hashlib.sha256(text.encode()).hexdigest()}
    nbpe_io.atomic_write_json(saved.folder / STATE_FILE, meta)
    return dataclasses.replace(saved, meta=meta)


def load_plan(saved: SavedState) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """The pending plan's document and arrays (``StateError`` when none is pending)."""
    where = f"state folder {str(saved.folder)!r}"
    pending = saved.pending_plan
    if pending is None:
        raise StateError(f"{where}: no plan is pending at step {saved.step}; run 'nbpe plan' "
                         "first")
    arrays = _read_checked(saved.folder, {"file": pending["npz"],
                                          "sha256": pending["npz_sha256"]}, where)
    doc = json.loads((saved.folder / pending["json"]).read_text(encoding="utf-8"))
    return doc, arrays


def save_update(saved: SavedState, *, poses: Any, log_w: Any, log_odds: Any,
                record: dict[str, Any], _before_commit: Any = None) -> SavedState:
    """Commit the belief after the pending plan's outcome: ``belief-<k+1>.npz``, then
    ``state.json`` with ``step = k + 1``, no pending plan, and ``record`` appended to the
    history. ``_before_commit`` (tests only) is called between the two writes."""
    k = saved.step + 1
    name = _belief_name(k)
    digest = _write_npz(saved.folder / name, poses=np.asarray(poses, np.float32),
                        log_w=np.asarray(log_w, np.float32),
                        log_odds=np.asarray(log_odds, np.float32))
    if _before_commit is not None:
        _before_commit()
    meta = dict(saved.meta)
    meta.update(step=k, belief={"file": name, "sha256": digest}, pending_plan=None,
                history=[*saved.meta["history"], record])
    nbpe_io.atomic_write_json(saved.folder / STATE_FILE, meta)
    return load(saved.folder)
