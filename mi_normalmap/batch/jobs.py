"""Jobs of a sweep as data: parsing, names, seeds, canonical values, resume keys, content hashes.

Nothing here renders or imports Mitsuba at module level; the functions that need Mitsuba
types (to turn them into plain values) import it when they meet one.

A *job* is a mapping of parameter updates (see docs/batch.md):

* ``"name"`` (optional): the output stem, ``frame_0000``, ``frame_0001``, ... by default;
  letters, digits, ``_ . -``, not starting with ``.``.
* ``"seed"`` / ``"spp"`` (optional): override the sweep's.
* a key with a ``.``: a parameter as :func:`mitsuba.traverse` names it (``light.position``,
  ``quad.to_world``, ``quad.bsdf.strength``, ``...normalmap.data``), or an alias
  (:data:`ALIASES`): ``SHAPE.rotate`` and ``TEXTURE.filename``;
* a key without a ``.`` (or written ``$name``): an XML ``$name`` parameter, for what
  traverse cannot reach (film size, sample count, plugin types, ...). Such a job reloads the
  scene with those parameters.

Values are plain Python (floats, ints, nested lists, strings for files and XML parameters),
numpy arrays, or Mitsuba / Dr.Jit values; :func:`plain` turns them into the canonical plain
form that is hashed into the resume key (:func:`job_key`) and written to the manifest.
"""
from __future__ import annotations

import csv
import hashlib
import io
import json
import math
import os
import re
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Mapping, Sequence

import numpy as np

from .._util import atomic_write

__all__ = ["ALIASES", "MAX_JOBS", "SweepJob", "job_key", "load_job_file", "normalize_jobs",
           "parse_values", "plain", "scene_content_hash", "write_csv", "values_to_jobs"]

#: At most this many jobs in one sweep (and values in one ``--values``): a typo such as
#: ``0:360:1000000000`` is refused instead of exhausting memory.
MAX_JOBS = 100_000

#: Alias suffixes: ``PREFIX.rotate`` = ``[ax, ay, az, degrees]`` or ``{"axis": [...],
#: "angle": deg}`` sets ``PREFIX.to_world`` to a rotation about the normalised axis through
#: the world origin applied after the loaded transform; ``PREFIX.filename`` = an image file
#: (relative to the XML's folder) sets ``PREFIX.data``, read as raw (linear) data, as normal
#: maps are.
ALIASES = {"rotate": "to_world", "filename": "data"}

_RESERVED = ("name", "seed", "spp")
_NAME = re.compile(r"^[A-Za-z0-9_-][A-Za-z0-9_.-]*$")
_XML_NAME = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")


# ---------------------------------------------------------------------------------------
# Values
# ---------------------------------------------------------------------------------------
def plain(value, where: str = "value"):
    """``value`` as plain JSON data: a float, a str, or nested lists of floats (integers
    become floats, so ``2`` and ``2.0`` are one value).

    Mitsuba transforms give their 4x4 (or 3x3) matrix; Dr.Jit arrays and numpy arrays
    give (nested) lists of floats with a JIT array's width-1 axis dropped; tensors give
    their nested lists. ``bool`` and non-finite numbers are refused.

    Raises:
        TypeError: a value of another type (``where`` names it in the message).
        ValueError: a NaN or infinity.
    """
    if isinstance(value, bool):
        raise TypeError(f"{where}={value!r}: booleans are not accepted; give 0 or 1")
    if isinstance(value, str):
        return value
    if isinstance(value, (int, np.integer, float, np.floating)):
        if not math.isfinite(value):
            raise ValueError(f"{where}={value!r}: must be finite")
        return float(value)
    if "Transform" in type(value).__name__ and hasattr(value, "matrix"):
        value = value.matrix
    try:
        arr = np.array(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise TypeError(f"{where}={value!r}: type {type(value).__name__} is not accepted; "
                        "give a number, a (nested) list of numbers, a string or a "
                        "Mitsuba value") from None
    if not np.isfinite(arr).all():
        raise ValueError(f"{where}: holds NaN or infinity")
    if type(value).__module__.startswith(("drjit", "mitsuba")) and "Tensor" not in \
            type(value).__name__ and arr.ndim >= 1 and arr.shape[-1] == 1:
        arr = arr[..., 0]  # a JIT array of width 1
    if arr.ndim == 0:
        return float(arr)
    return arr.tolist()


# ---------------------------------------------------------------------------------------
# Jobs
# ---------------------------------------------------------------------------------------
@dataclass(frozen=True)
class SweepJob:
    """One normalised job.

    Attributes:
        index: position in the sweep (0-based).
        name: output stem (``<out_dir>/<name>.exr``).
        seed, spp: sampler seed and samples per pixel.
        updates: traverse names (or aliases) -> canonical plain values (:func:`plain`).
        xml_params: XML ``$name`` parameters -> strings (reload on change).
    """

    index: int
    name: str
    seed: int
    spp: int
    updates: dict = field(default_factory=dict)
    xml_params: dict = field(default_factory=dict)

    def as_dict(self) -> dict:
        """The job as plain data (what travels to a Dask worker and into the manifest)."""
        return {"index": self.index, "name": self.name, "seed": self.seed, "spp": self.spp,
                "updates": self.updates, "xml_params": self.xml_params}

    @classmethod
    def from_dict(cls, d: Mapping) -> "SweepJob":
        return cls(d["index"], d["name"], d["seed"], d["spp"], dict(d["updates"]),
                   dict(d["xml_params"]))


def _count(value, name: str, low: int, where: str) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low:
        raise ValueError(f"{where}: {name}={value!r} is invalid; accepted: an integer >= {low}")
    if name == "seed" and value >= 2 ** 32:
        raise ValueError(f"{where}: seed={value!r} is invalid; accepted: 0 <= seed < 2**32")
    return int(value)


def _xml_value(value, where: str) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (str, int, float, np.integer, np.floating)):
        if isinstance(value, (int, np.integer)):
            return str(int(value))
        return value if isinstance(value, str) else repr(plain(value, where))
    raise TypeError(f"{where}: an XML parameter takes a str, int, float or bool; got "
                    f"{type(value).__name__}")


def normalize_jobs(jobs: Iterable[Mapping], *, spp: int, seed: int = 0) -> list[SweepJob]:
    """Check and normalise ``jobs`` (module docstring) into :class:`SweepJob` in job order.

    Raises:
        TypeError / ValueError: a job that is not a mapping, a bad name, seed, spp or value,
            two jobs with one name, an empty sweep, or more than :data:`MAX_JOBS` jobs; the
            message names the job by index and the key.
    """
    spp = _count(spp, "spp", 1, "render_sweep")
    seed = _count(seed, "seed", 0, "render_sweep")
    out: list[SweepJob] = []
    names: dict[str, int] = {}
    for i, job in enumerate(jobs):
        if i >= MAX_JOBS:
            raise ValueError(f"render_sweep: more than {MAX_JOBS} jobs; split the sweep")
        where = f"jobs[{i}]"
        if not isinstance(job, Mapping):
            raise TypeError(f"{where} is a {type(job).__name__}; accepted: a dict of "
                            "parameter updates")
        name = job.get("name", f"frame_{i:04d}")
        if not isinstance(name, str) or not _NAME.match(name) or len(name) > 200:
            raise ValueError(f"{where}: name={name!r} is invalid; accepted: letters, digits, "
                             "'_', '.', '-' (not starting with '.'), at most 200 characters")
        if name.lower() in names:
            raise ValueError(f"jobs[{names[name.lower()]}] and {where} have the same name "
                             f"{name!r} (one output file)")
        names[name.lower()] = i
        updates, xml = {}, {}
        for key, value in job.items():
            if key in _RESERVED:
                continue
            if not isinstance(key, str) or not key:
                raise TypeError(f"{where}: key {key!r} must be a non-empty str")
            if "." in key:
                leaf = key.rsplit(".", 1)[1]
                if leaf == "filename" and not isinstance(value, (str, os.PathLike)):
                    raise TypeError(f"{where}: {key} takes a file name; got {value!r}")
                updates[key] = (os.fspath(value) if leaf == "filename"
                                else plain(value, f"{where}: {key}"))
            else:
                bare = key[1:] if key.startswith("$") else key
                if not _XML_NAME.match(bare):
                    raise ValueError(f"{where}: {key!r} is neither a traverse name (with a "
                                     "'.') nor an XML $parameter name")
                xml[bare] = _xml_value(value, f"{where}: {key}")
        targets = [ALIASES.get(k.rsplit(".", 1)[1], k.rsplit(".", 1)[1]) for k in updates]
        full = [k.rsplit(".", 1)[0] + "." + t for k, t in zip(updates, targets)]
        if len(set(full)) != len(full):
            raise ValueError(f"{where}: sets one parameter twice (an alias and its target?): "
                             f"{sorted(updates)}")
        out.append(SweepJob(i, name, _count(job.get("seed", seed), "seed", 0, where),
                            _count(job.get("spp", spp), "spp", 1, where), updates, xml))
    if not out:
        raise ValueError("render_sweep: jobs is empty; give at least one job")
    return out


def job_key(job: SweepJob, *, variant: str, scene_hash: str, load_params: Mapping,
            files: Mapping[str, str] | None = None) -> str:
    """The resume key: SHA-256 of the job's canonical JSON (keys sorted, so the order in
    which parameters were given does not matter), spp, seed, the variant, the scene's
    content hash, the XML parameters it was loaded with and ``files`` (content hashes of
    the images ``.filename`` aliases name)."""
    data = {"updates": job.updates, "xml": {**dict(load_params), **job.xml_params},
            "spp": job.spp, "seed": job.seed, "variant": variant, "scene": scene_hash,
            "files": dict(files or {})}
    text = json.dumps(data, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()


# ---------------------------------------------------------------------------------------
# Content hash of a scene and the files it references
# ---------------------------------------------------------------------------------------
_FILE_HASHES: dict[tuple, str] = {}


def _file_hash(path: Path) -> str:
    try:
        st = path.stat()
    except OSError:
        return "missing"
    key = (str(path), st.st_size, st.st_mtime_ns)
    if key not in _FILE_HASHES:
        h = hashlib.sha256()
        with open(path, "rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                h.update(block)
        _FILE_HASHES[key] = h.hexdigest()
    return _FILE_HASHES[key]


def _substitute(text: str, params: Mapping[str, str]) -> str:
    return re.sub(r"\$([A-Za-z_][A-Za-z0-9_]*)", lambda m: params.get(m[1], m[0]), text)


def _xml_files(path: Path, params: Mapping[str, str], seen: set) -> list[Path]:
    """The files ``path`` references (``filename`` properties and includes), recursively."""
    if path in seen:
        return []
    seen.add(path)
    try:
        root = ET.parse(path).getroot()
    except (ET.ParseError, OSError):
        return []
    defaults = {e.get("name"): e.get("value", "") for e in root.iter("default")}
    values = {**defaults, **params}
    found = []
    for e in root.iter():
        if e.tag == "include":
            raw = e.get("filename")
        elif e.get("name") == "filename":
            raw = e.get("value")
        else:
            continue
        if not raw:
            continue
        target = Path(_substitute(raw, values))
        target = target if target.is_absolute() else path.parent / target
        found.append(target)
        if e.tag == "include":
            found += _xml_files(target, params, seen)
    return found


def scene_content_hash(scene, params: Mapping[str, str] | None = None) -> str:
    """SHA-256 over a scene's content: the XML file and every file it references
    (``<string name="filename">`` of textures, meshes, ..., and ``<include>``s, with
    ``$parameters`` substituted), or a scene dict's canonical JSON and the files its
    ``filename`` entries name. A loaded ``mi.Scene`` has no file: ``""``.

    Edit the XML, a texture or a mesh and the hash changes, so a resumed sweep renders again.
    """
    params = {k: str(v) for k, v in (params or {}).items()}
    h = hashlib.sha256()
    if isinstance(scene, (str, os.PathLike)):
        path = Path(scene).resolve()
        h.update(b"xml\0" + _file_hash(path).encode())
        files = sorted(set(_xml_files(path, params, set())))
        h.update(json.dumps(params, sort_keys=True).encode())
    elif isinstance(scene, Mapping):
        files = []

        def walk(node):
            if isinstance(node, Mapping):
                for k, v in node.items():
                    if k == "filename" and isinstance(v, (str, os.PathLike)):
                        files.append(Path(v).resolve())
                    walk(v)
        walk(scene)
        h.update(json.dumps(scene, sort_keys=True, default=repr).encode())
        files = sorted(set(files))
    else:
        return ""
    for f in files:
        h.update(f"\0{f.name}\0{_file_hash(f)}".encode())
    return h.hexdigest()


# ---------------------------------------------------------------------------------------
# Job lists from text: --values, job files
# ---------------------------------------------------------------------------------------
def parse_values(text: str) -> list[str]:
    """Parse a sweep's values: ``"a,b,c"`` (listed) or ``"start:stop:count"`` (evenly spaced).

    ``start:stop:count`` gives ``count`` numbers from ``start`` to ``stop`` *exclusive*, as
    ``numpy.linspace(start, stop, count, endpoint=False)`` (so ``0:360:12`` is a full turn in
    30 degree steps without repeating 0 = 360). Numbers are formatted with ``repr`` of the
    float (round-trip exact) or as integers when integral.

    Raises:
        ValueError: an empty value, a malformed range, ``count < 1`` or ``count >``
            :data:`MAX_JOBS` (checked before anything is allocated).
    """
    if not isinstance(text, str):
        raise TypeError(f"parse_values: text must be a str, got {type(text).__name__}")
    if ":" in text:
        parts = text.split(":")
        try:
            if len(parts) != 3:
                raise IndexError
            start, stop, count = float(parts[0]), float(parts[1]), int(parts[2])
        except (ValueError, IndexError):
            raise ValueError(f"parse_values: {text!r} is not start:stop:count (e.g. 0:360:12)"
                             ) from None
        if not 1 <= count <= MAX_JOBS or not (math.isfinite(start) and math.isfinite(stop)):
            raise ValueError(f"parse_values: {text!r}: need finite start/stop and "
                             f"1 <= count <= {MAX_JOBS}")
        values = np.linspace(start, stop, count, endpoint=False)
        return [str(int(v)) if float(v).is_integer() else repr(float(v)) for v in values]
    values = [v.strip() for v in text.split(",")]
    if any(not v for v in values):
        raise ValueError(f"parse_values: {text!r} has an empty value; accepted: a,b,c or "
                         "start:stop:count")
    if len(values) > MAX_JOBS:
        raise ValueError(f"parse_values: more than {MAX_JOBS} values")
    return values


def _number_or_vector(text: str, where: str):
    """``"0.5"`` -> 0.5, ``"0.5 1 1.2"`` -> [0.5, 1.0, 1.2], JSON (``[..]``) as JSON."""
    text = text.strip()
    try:
        if text.startswith("[") or text.startswith("{"):
            return json.loads(text)
        parts = [float(p) for p in text.split()]
    except ValueError:
        raise ValueError(f"{where}: {text!r} is not a number, a space-separated vector or "
                         "JSON") from None
    if not parts:
        raise ValueError(f"{where}: empty value")
    return parts[0] if len(parts) == 1 else parts


def values_to_jobs(param: str, values: Sequence[str]) -> list[dict]:
    """One job per value: ``param`` a traverse name or alias (values parsed as numbers,
    space-separated vectors or JSON; a ``.filename`` alias takes the text as a file name)
    or an XML ``$parameter`` (values kept as text)."""
    if "." in param and not param.endswith(".filename"):
        return [{param: _number_or_vector(v, f"--values for {param}")} for v in values]
    return [{param: v} for v in values]


def load_job_file(path) -> list[dict]:
    """Jobs from a JSON file (a list of objects, or ``{"jobs": [...]}``) or a CSV file (a
    header of keys; cells parsed as for :func:`values_to_jobs`, empty cells left out).

    Raises:
        FileNotFoundError: no such file.
        ValueError: malformed JSON/CSV, another extension, more than :data:`MAX_JOBS` rows.
    """
    path = Path(path)
    text = path.read_text(encoding="utf-8")
    if path.suffix.lower() == ".json":
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise ValueError(f"{path}: not valid JSON ({exc})") from None
        if isinstance(data, Mapping):
            data = data.get("jobs")
        if not isinstance(data, list) or not all(isinstance(j, Mapping) for j in data):
            raise ValueError(f"{path}: expected a list of job objects (or {{\"jobs\": [...]}})")
        jobs = data
    elif path.suffix.lower() == ".csv":
        jobs = []
        for r, row in enumerate(csv.DictReader(io.StringIO(text))):
            job = {}
            for key, cell in row.items():
                if key is None or cell is None or cell.strip() == "":
                    continue
                key = key.strip()
                if key in ("seed", "spp"):
                    try:
                        job[key] = int(cell)
                    except ValueError:
                        raise ValueError(f"{path}: row {r + 1}: {key}={cell!r} is not an "
                                         "integer") from None
                elif key == "name" or "." not in key or key.endswith(".filename"):
                    job[key] = cell.strip()
                else:
                    job[key] = _number_or_vector(cell, f"{path}: row {r + 1}: {key}")
            jobs.append(job)
    else:
        raise ValueError(f"{path}: a job file must be .json or .csv")
    if len(jobs) > MAX_JOBS:
        raise ValueError(f"{path}: more than {MAX_JOBS} jobs")
    return jobs


def write_csv(path, columns: Sequence[str], rows) -> Path:
    """Write a CSV table (header ``columns``, then ``rows``) to ``path`` atomically."""
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(columns)
    writer.writerows(rows)
    data = buffer.getvalue().encode("utf-8")
    return atomic_write(path, lambda f: f.write(data))
