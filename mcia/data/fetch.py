"""The source data from its public sources, each file checked against the package's SHA-256 registry.

Datasets (destination ``<data>/<name>/...``, the layout every command reads):

| name | what | source |
|---|---|---|
| ``cmu_duets`` | CMU subjects 60 + 61, salsa, 13 pairs (26 BVH) | B. Hahne's BVH conversion, as kept in ``beemsoft/webxr-handtracking-playground`` |
| ``cmu_interactions`` | CMU subjects 18 + 19, walk and shake hands | the MotionBuilder-friendly conversion, as kept in ``CIBIT-UC/point-light-walker-paradigm`` |
| ``sbu_interaction`` | SBU Kinect Interaction v2.0, clean skeletons (282 sequences) | the copy in ``fandulu/Keras-for-Co-occurrence-...`` (byte-identical to the files the fighting model was trained on) |

The registry (``registry.txt``) holds the SHA-256 and size of every file, the same hashes as
the shipped models' ``TRAINING.md``. The URLs are pinned to repository commits. A mirror
serving a copy of a data folder (``<url>/<name>/<file>``) replaces them all:
``MCIA_DATA_URL`` or ``--base-url``.

Where the data goes (:func:`data_dir`): ``MCIA_DATA`` if set; else ``../shared/data`` beside
the checkout when it exists (this project's own layout); else ``$XDG_DATA_HOME/mcia`` or
``~/.local/share/mcia``. Never the current directory.
"""

from __future__ import annotations

import hashlib
import os
import urllib.error
import urllib.request
from pathlib import Path
from typing import Callable, NamedTuple

REGISTRY = Path(__file__).with_name("registry.txt")
REPO_ROOT = Path(__file__).resolve().parents[2]
DATA_ENV = "MCIA_DATA"
URL_ENV = "MCIA_DATA_URL"

_RAW = "https://raw.githubusercontent.com"
# Where each dataset's files are published, pinned to a commit; file path -> URL.
SOURCES: dict[str, Callable[[str], str]] = {
    "cmu_duets": lambda rel: f"{_RAW}/beemsoft/webxr-handtracking-playground/"
                             f"c75be0627feb6cd30ed1e269a7b4a32f26e99404/public/shared/bvh/{rel[:2]}/{rel}",
    "cmu_interactions": lambda rel: f"{_RAW}/CIBIT-UC/point-light-walker-paradigm/"
                                    f"caa2efb5b0b0fcebcefa385dfe99d07c6a956d5a/stimuli/libs/BiomotionToolbox/"
                                    f"BiomotionToolbox/BioMotionToolboxDemos/actions/{rel}",
    "sbu_interaction": lambda rel: f"{_RAW}/fandulu/Keras-for-Co-occurrence-Feature-Learning-from-Skeleton-Data-for-"
                                   f"Action-Recognition/aedd8f564c937d48f0b8381d3f22ccdabbb88be3/data/SBU/{rel}",
}
TERMS = {
    "cmu_duets": "CMU Graphics Lab Motion Capture Database (mocap.cs.cmu.edu): free for research and commercial use; "
                 "BVH conversion by Bruce Hahne (cgspeed.com).",
    "cmu_interactions": "CMU Graphics Lab Motion Capture Database (mocap.cs.cmu.edu); BVH conversion by Bruce Hahne.",
    "sbu_interaction": "SBU Kinect Interaction v2.0: research use only; cite Yun et al., HAU3D (CVPR Workshops) 2012. "
                       "Dataset page: https://www3.cs.stonybrook.edu/~kyun/research/kinect_interaction/index.html",
}
DEFAULT_DATASETS = ("cmu_duets", "cmu_interactions")  # SBU only when asked for (its terms)


class Entry(NamedTuple):
    """One registered file."""

    sha256: str
    path: str  # relative to the data folder: "<dataset>/<file>"
    size: int

    @property
    def dataset(self) -> str:
        return self.path.split("/", 1)[0]


def read_registry(path: str | os.PathLike = REGISTRY) -> list[Entry]:
    """The registry's entries; a malformed line is an error naming it."""
    entries = []
    for number, line in enumerate(Path(path).read_text().splitlines(), start=1):
        if not line.strip() or line.startswith("#"):
            continue
        parts = line.split()
        if len(parts) != 3 or len(parts[0]) != 64 or not parts[2].isdigit():
            raise ValueError(f"{path}:{number}: expected 'sha256 path size', got {line!r}")
        entries.append(Entry(parts[0].lower(), parts[1], int(parts[2])))
    return entries


def data_dir() -> Path:
    """The data folder: ``MCIA_DATA``, else ``../shared/data`` beside the checkout, else the user's data home."""
    if os.environ.get(DATA_ENV):
        return Path(os.environ[DATA_ENV]).expanduser()
    beside = REPO_ROOT.parent / "shared" / "data"
    if beside.is_dir():
        return beside
    home = Path(os.environ.get("XDG_DATA_HOME") or Path.home() / ".local" / "share")
    return home / "mcia"


def source_url(entry: Entry, base_url: str | None = None) -> str:
    """Where ``entry`` is fetched from: the mirror ``base_url`` (``<base>/<path>``) or its pinned source."""
    if base_url:
        return f"{base_url.rstrip('/')}/{entry.path}"
    dataset, rel = entry.path.split("/", 1)
    return SOURCES[dataset](rel)


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


class FetchError(ValueError):
    """A file could not be fetched or did not match the registry (the message says which and why)."""


class NetworkError(FetchError):
    """The source could not be reached at all (no network, wrong mirror): the rest is not tried."""


def fetch_file(entry: Entry, dest: Path, base_url: str | None = None, timeout: float = 30.0) -> bool:
    """Make ``dest / entry.path`` the registered file. -> True if downloaded, False if already there.

    The download goes to ``<file>.part`` and replaces the target only when its SHA-256 matches.
    """
    target = dest / entry.path
    if target.is_file() and sha256_file(target) == entry.sha256:
        return False
    url = source_url(entry, base_url)
    target.parent.mkdir(parents=True, exist_ok=True)
    part = target.with_name(target.name + ".part")
    h = hashlib.sha256()
    try:
        with urllib.request.urlopen(url, timeout=timeout) as response, open(part, "wb") as out:
            for block in iter(lambda: response.read(1 << 20), b""):
                h.update(block)
                out.write(block)
    except urllib.error.HTTPError as e:
        part.unlink(missing_ok=True)
        raise FetchError(f"{entry.path}: {url} answered HTTP {e.code} ({e.reason})") from None
    except (urllib.error.URLError, OSError) as e:
        part.unlink(missing_ok=True)
        reason = getattr(e, "reason", e)
        raise NetworkError(f"{entry.path}: cannot reach {url} ({reason}); check the network, or set "
                         f"{URL_ENV} to a mirror") from None
    if h.hexdigest() != entry.sha256:
        part.unlink(missing_ok=True)
        raise FetchError(f"{entry.path}: SHA-256 mismatch (expected {entry.sha256}, got {h.hexdigest()}) from "
                         f"{url}; the file was not kept")
    os.replace(part, target)
    return True


def select(entries: list[Entry], datasets: tuple[str, ...]) -> list[Entry]:
    unknown = sorted(set(datasets) - set(SOURCES))
    if unknown:
        raise ValueError(f"unknown dataset(s) {unknown}; choose from {sorted(SOURCES)}")
    return [e for e in entries if e.dataset in datasets]


def fetch(datasets: tuple[str, ...] = DEFAULT_DATASETS, dest: str | os.PathLike | None = None,
          base_url: str | None = None, progress: Callable[[Entry, bool], None] | None = None,
          registry: list[Entry] | None = None) -> dict:
    """Fetch every registered file of ``datasets`` into ``dest`` (default :func:`data_dir`).

    Keeps going past a file that fails its check; stops when the source cannot be reached.
    -> ``{"dest", "fetched", "present", "failed": [messages], "not_tried"}``.
    """
    dest = Path(dest).expanduser() if dest is not None else data_dir()
    base_url = base_url or os.environ.get(URL_ENV) or None
    entries = select(read_registry() if registry is None else registry, tuple(datasets))
    summary = {"dest": str(dest), "fetched": 0, "present": 0, "failed": [], "not_tried": 0}
    for k, entry in enumerate(entries):
        try:
            downloaded = fetch_file(entry, dest, base_url)
        except FetchError as e:
            summary["failed"].append(str(e))
            if progress:
                progress(entry, False)
            if isinstance(e, NetworkError):  # every other file would wait out the same timeout
                summary["not_tried"] = len(entries) - k - 1
                break
            continue
        summary["fetched" if downloaded else "present"] += 1
        if progress:
            progress(entry, True)
    return summary
