"""The real test footage: the one place that finds it, checks it and fetches it.

Every file of the footage (docs/footage.md) is a file of a public GitHub repository at a pinned
commit.  ``footage_registry.json`` beside this module lists them, generated from the copy's
``sources.json`` by ``tools/make_footage_registry.py``: the path in the copy, the URL below the
base URL (``OWNER/REPO/COMMIT/PATH-IN-REPO``, percent-encoded) and the sha256 of what is downloaded.

Where the footage is (:func:`resolve`, first match wins):

1. ``$SOFTTRACK_DATA`` when set, and then only it: an incomplete one is an error, not a fallback;
2. ``../shared/data`` beside the repository when it is complete (it is only ever read);
3. the cache, ``~/.cache/softtrack/data`` (``$XDG_CACHE_HOME/softtrack/data``), which
   :func:`fetch` fills (``make setup`` runs ``python -m softtrack.footage fetch --setup``).

"Complete" means every file of the registry is there with its sha256; a file converted at fetch
time (the da Vinci clip: PNG upstream, JPEG here) is complete when it has the copy's sha256 or,
failing that, decodes as an image, since another libjpeg may encode the same pixels differently.

A download goes to a temporary name, is checked against its sha256 (pooch), and only then renamed
into place: an interrupted or corrupt download never stands where a good file was, or is looked for.
"""

from __future__ import annotations

import argparse
import functools
import hashlib
import json
import os
import shutil
import sys
import urllib.parse
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import List, Mapping, Optional, Sequence

from softtrack.cli import UserError

REGISTRY_PATH = Path(__file__).with_name("footage_registry.json")
#: the copy beside the repository's clone (CI and the development machines have one)
SHARED_DIR = Path(__file__).resolve().parents[2].parent / "shared" / "data"
#: where upstream files come from unless a mirror is named; the registry's URLs are below it
DEFAULT_BASE_URL = "https://raw.githubusercontent.com/"
ENV_DATA = "SOFTTRACK_DATA"
ENV_MIRROR = "SOFTTRACK_DATA_MIRROR"
#: the one conversion at fetch time: upstream PNG -> JPEG quality 95, as the copy was made
PNG_TO_JPEG_Q95 = "png_to_jpeg_q95"
#: in the cache: the one line of the last failed fetch, repeated by the resolver until one succeeds
FAILURE_RECORD = ".fetch-failed"
#: in the cache: where downloads are made and checked before they are renamed into place
STAGING = ".download"
LFS_POINTER_PREFIX = b"version https://git-lfs.github.com/spec/"
HELP = (f"set {ENV_DATA} to a complete copy, or fetch it with `make footage` ({ENV_MIRROR}=URL"
        " for a mirror; docs/footage.md)")


class FootageError(UserError):
    """No complete copy of the footage, or a fetch that failed: one line for the user."""


class LfsPointerError(Exception):
    """A Git LFS pointer came instead of the file (not retried: asking again brings the same)."""


# --- the registry ------------------------------------------------------------------------------

def registry_from_sources(sources: Mapping) -> dict:
    """The registry for ``sources.json``'s content: one entry per file, sorted by path.

    An entry is ``{"path", "url", "sha256"}`` (``sha256``: of the download); a file stored in the
    copy in another format adds ``"convert"`` and ``"copy_sha256"`` (the copy's own file).
    """
    files = []
    for source in sorted(sources["files"], key=lambda s: s["path"]):
        url = "/".join([source["repo"], source["commit"],
                        urllib.parse.quote(source["upstream_path"], safe="/")])
        entry = {"path": source["path"], "url": url,
                 "sha256": source.get("upstream_sha256", source["sha256"])}
        if "upstream_sha256" in source and source["upstream_sha256"] != source["sha256"]:
            upstream_ext = Path(source["upstream_path"]).suffix.lower()
            if (upstream_ext, Path(source["path"]).suffix.lower()) != (".png", ".jpg"):
                raise ValueError(f"{source['path']}: no conversion from {upstream_ext} known")
            entry["convert"] = PNG_TO_JPEG_Q95
            entry["copy_sha256"] = source["sha256"]
        files.append(entry)
    return {"about": "The real test footage, file by file: generated from sources.json by"
                     " tools/make_footage_registry.py; do not edit (docs/footage.md).",
            "base_url": DEFAULT_BASE_URL, "files": files}


@functools.lru_cache(maxsize=None)
def _load_registry(path: str) -> dict:
    with open(path) as f:
        return json.load(f)


def registry_files(path: Path = REGISTRY_PATH) -> List[dict]:
    """The registry's entries (see :func:`registry_from_sources`)."""
    return _load_registry(str(path))["files"]


# --- is a copy complete? -----------------------------------------------------------------------

def sha256_of(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _is_readable_image(path: Path) -> bool:
    import cv2

    return cv2.imread(str(path), cv2.IMREAD_UNCHANGED) is not None


def file_problem(root: Path, entry: Mapping) -> Optional[str]:
    """Why ``entry``'s file under ``root`` is not good ("missing", ...), or None when it is."""
    path = root / entry["path"]
    if not path.is_file():
        return "missing"
    digest = sha256_of(path)
    if "convert" not in entry:
        return None if digest == entry["sha256"] else "sha256 mismatch"
    if digest == entry.get("copy_sha256") or _is_readable_image(path):
        return None
    return "not a readable image"


def first_problem(root: Path, files: Sequence[Mapping]) -> Optional[str]:
    """``"PATH: why"`` for the first file of ``files`` that ``root`` lacks, or None: complete."""
    if not root.is_dir():
        return "no such folder"
    for entry in files:
        problem = file_problem(root, entry)
        if problem:
            return f"{entry['path']}: {problem}"
    return None


# --- where the footage is ----------------------------------------------------------------------

def default_cache_dir() -> Path:
    """``~/.cache/softtrack/data``, or below ``$XDG_CACHE_HOME`` when that is set (as pooch's
    own cache would be; written out so that finding the footage needs no third-party import)."""
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "softtrack" / "data"


def resolve(env: Mapping[str, str] = os.environ, files: Optional[Sequence[Mapping]] = None,
            shared: Path = SHARED_DIR, cache: Optional[Path] = None) -> Path:
    """The folder of a complete copy of the footage (module docstring); FootageError if none."""
    files = registry_files() if files is None else files
    if env.get(ENV_DATA):
        root = Path(env[ENV_DATA])
        problem = first_problem(root, files)
        if problem:
            raise FootageError(f"{ENV_DATA}={root} is not a complete copy of the test footage"
                               f" ({problem}); point it at a complete copy (docs/footage.md)")
        return root
    if first_problem(shared, files) is None:
        return shared
    cache = default_cache_dir() if cache is None else cache
    problem = first_problem(cache, files)
    if problem is None:
        return cache
    record = cache / FAILURE_RECORD
    if record.is_file():
        raise FootageError(record.read_text().strip())
    raise FootageError(f"test footage not found: no complete copy in {shared} or in the cache"
                       f" {cache} ({problem}); {HELP}")


@functools.lru_cache(maxsize=None)
def _resolve_cached(data_env: Optional[str], cache_env: Optional[str]) -> Path:
    env = {ENV_DATA: data_env} if data_env else {}
    return resolve(env)


def data_dir() -> Path:
    """The footage folder for this process's environment (:func:`resolve`, checked once)."""
    return _resolve_cached(os.environ.get(ENV_DATA), os.environ.get("XDG_CACHE_HOME"))


# --- fetching ----------------------------------------------------------------------------------

class _LfsGuardDownloader:
    """pooch's HTTP download, refusing a Git LFS pointer (hosts serve those for LFS files)."""

    def __init__(self):
        import pooch

        self._http = pooch.HTTPDownloader(timeout=30)

    def __call__(self, url, output_file, pooch_instance, check_only=False):
        result = self._http(url, output_file, pooch_instance, check_only=check_only)
        if not check_only:
            with open(output_file, "rb") as f:
                if f.read(len(LFS_POINTER_PREFIX)) == LFS_POINTER_PREFIX:
                    raise LfsPointerError(url)
        return result


def failure_reason(exc: BaseException) -> str:
    """A few words for why a download failed (requests' own messages run to several lines)."""
    import requests

    if isinstance(exc, LfsPointerError):
        return "a Git LFS pointer came instead of the file"
    if isinstance(exc, requests.HTTPError) and exc.response is not None:
        return f"HTTP {exc.response.status_code} {exc.response.reason}"
    if isinstance(exc, requests.exceptions.ChunkedEncodingError):
        return "the download was cut off"
    if isinstance(exc, requests.Timeout):
        return "timed out"
    if isinstance(exc, requests.ConnectionError):
        return "cannot connect (offline?)"
    if isinstance(exc, ValueError) and "hash" in str(exc).lower():
        return "sha256 mismatch: corrupt, or not the pinned file"
    return " ".join(f"{type(exc).__name__}: {exc}".split())[:200]


def _convert_png_to_jpeg(png: Path, jpeg: Path) -> None:
    """Decode the upstream PNG and write it as JPEG quality 95, as the copy was made."""
    import cv2

    image = cv2.imread(str(png), cv2.IMREAD_COLOR)
    ok, encoded = (False, None) if image is None else cv2.imencode(
        ".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, 95])
    if not ok:
        raise ValueError(f"cannot convert {png.name} to JPEG")
    jpeg.write_bytes(encoded.tobytes())


def _fetch_one(downloads, downloader, cache: Path, entry: Mapping) -> None:
    """Download one registry entry into the cache: staged, hash-checked, then renamed."""
    staged = Path(downloads.fetch(f"{STAGING}/{entry['path']}.upstream", downloader=downloader))
    if entry.get("convert") == PNG_TO_JPEG_Q95:
        converted = staged.with_name(staged.name + ".jpg")
        _convert_png_to_jpeg(staged, converted)
        staged.unlink()
        staged = converted
    os.replace(staged, cache / entry["path"])


def fetch(cache: Path, files: Sequence[Mapping], base_url: str, retries: int = 2,
          workers: int = 4, log=None) -> int:
    """Fill ``cache`` with every file of ``files`` it lacks from ``base_url``; how many it fetched.

    Raises FootageError (and records its line in the cache, for :func:`resolve`) on the first
    failure; files fetched before it stay, so a later run fetches only the rest.
    """
    import pooch

    pooch.get_logger().setLevel("WARNING")  # not one line per file
    todo = [entry for entry in files if file_problem(cache, entry)]
    record = cache / FAILURE_RECORD
    if not todo:
        record.unlink(missing_ok=True)
        return 0
    base_url = base_url if base_url.endswith("/") else base_url + "/"
    downloads = pooch.create(
        path=cache, base_url=base_url, retry_if_failed=retries,
        registry={f"{STAGING}/{e['path']}.upstream": f"sha256:{e['sha256']}" for e in todo},
        urls={f"{STAGING}/{e['path']}.upstream": base_url + e["url"] for e in todo})
    # Made before the threads start: pooch's makedirs of a missing folder races with itself.
    for entry in todo:
        (cache / STAGING / entry["path"]).parent.mkdir(parents=True, exist_ok=True)
        (cache / entry["path"]).parent.mkdir(parents=True, exist_ok=True)
    if log:
        log(f"footage: fetching {len(todo)} files from {base_url} into {cache}")
    downloader = _LfsGuardDownloader()
    failure = None
    with ThreadPoolExecutor(max_workers=workers) as pool:
        jobs = [(entry, pool.submit(_fetch_one, downloads, downloader, cache, entry))
                for entry in todo]
        for entry, job in jobs:
            try:
                job.result()
            except Exception as exc:  # every cause becomes the one line below
                if failure is None:
                    failure = (f"test footage not fetched: {entry['path']}: {failure_reason(exc)}"
                               f" ({base_url}{entry['url']}); {HELP}")
                    for _, other in jobs:
                        other.cancel()
    shutil.rmtree(cache / STAGING, ignore_errors=True)
    if failure:
        record.write_text(failure + "\n")
        raise FootageError(failure)
    record.unlink(missing_ok=True)
    return len(todo)


# --- command line ------------------------------------------------------------------------------

def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m softtrack.footage",
        description="Find, check or fetch the real test footage (docs/footage.md).")
    parser.add_argument("command", choices=["path", "check", "fetch"],
                        help="path: print the folder of a complete copy; check: the same, quietly;"
                             " fetch: fill the cache when no complete copy is found")
    parser.add_argument("--setup", action="store_true",
                        help="fetch as `make setup` does: a failure is a warning, exit status 0")
    parser.add_argument("--base-url", default=None,
                        help=f"mirror to fetch from, laid out as OWNER/REPO/COMMIT/PATH (default:"
                             f" ${ENV_MIRROR}, else the registry's)")
    parser.add_argument("--registry", type=Path, default=REGISTRY_PATH, help=argparse.SUPPRESS)
    parser.add_argument("--shared", type=Path, default=SHARED_DIR,
                        help="the copy beside the repository (default: %(default)s)")
    parser.add_argument("--cache", type=Path, default=None,
                        help="the cache (default: ~/.cache/softtrack/data)")
    parser.add_argument("--retries", type=int, default=2,
                        help="attempts after a failed download of a file (default: %(default)s)")
    return parser


def main(argv: Optional[List[str]] = None) -> int:
    args = build_parser().parse_args(argv)
    files = registry_files(args.registry)
    cache = default_cache_dir() if args.cache is None else args.cache
    try:
        try:
            root = resolve(os.environ, files, args.shared, cache)
        except FootageError:
            if args.command != "fetch" or os.environ.get(ENV_DATA):
                raise
            base_url = (args.base_url or os.environ.get(ENV_MIRROR)
                        or _load_registry(str(args.registry))["base_url"])
            count = fetch(cache, files, base_url, retries=args.retries,
                          log=lambda line: print(line, flush=True))
            root = resolve(os.environ, files, args.shared, cache)
            print(f"footage: fetched {count} files; complete copy in {root}")
            return 0
    except FootageError as exc:
        if args.setup:
            print(f"softtrack: warning: {exc}", file=sys.stderr)
            return 0
        print(f"softtrack: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("softtrack: interrupted", file=sys.stderr)
        return 130
    if args.command == "path":
        print(root)
    elif args.command == "fetch":
        print(f"footage: complete copy in {root}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
