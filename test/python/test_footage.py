"""The footage's one resolver, its committed registry, and its fetch end to end.

The fetch is tested against a real HTTP server on 127.0.0.1 serving real files of the copy in use
under the registry's URL layout (OWNER/REPO/COMMIT/PATH), named as the mirror (base URL), with a
temporary cache: no internet is needed.
"""

import hashlib
import json
import os
import subprocess
import sys
import threading
import urllib.parse
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import cv2
import numpy as np
import pytest

from softtrack import footage

REPO = Path(__file__).resolve().parents[2]
#: a few real files of the copy, fetched as they are (a PNG, a JPEG, a YAML, a JSON)
DIRECT = ["surgt_stereo/rectify.yaml", "cholec_clip/bbox_video3.json",
          "davinci_stereo/tools/tool_mask/0005.png", "davinci_stereo/tools/left/0005.jpg"]
#: a da Vinci clip frame: PNG upstream (a path with a space), converted to JPEG by the fetch
CONVERTED = "davinci_stereo/clip/left/0000.jpg"


def sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


class FootageServer:
    """Serves ``content`` (unquoted URL path -> bytes); ``faults`` maps a URL path to what goes
    wrong with it: "missing" (404), "corrupt" (other bytes), "cut" (the connection closes half-way
    through the file), "cut_once" (only the first time), "lfs" (a Git LFS pointer)."""

    def __init__(self, content):
        self.content = content
        self.faults = {}
        self.requests = []
        server = self

        class Handler(BaseHTTPRequestHandler):
            def do_GET(self):
                path = urllib.parse.unquote(urllib.parse.urlsplit(self.path).path).lstrip("/")
                server.requests.append(path)
                fault = server.faults.get(path)
                body = server.content.get(path)
                if body is None or fault == "missing":
                    self.send_error(404)
                    return
                if fault == "corrupt":
                    body = body[:-16] + b"\0" * 16
                if fault == "lfs":
                    body = (b"version https://git-lfs.github.com/spec/v1\noid sha256:"
                            + sha256(body).encode() + b"\nsize %d\n" % len(body))
                self.send_response(200)
                self.send_header("Content-Length", str(len(body)))
                self.end_headers()
                if fault in ("cut", "cut_once"):
                    if fault == "cut_once":
                        del server.faults[path]
                    self.wfile.write(body[:len(body) // 2])
                    self.wfile.flush()
                    self.close_connection = True
                    return
                self.wfile.write(body)

            def log_message(self, *args):
                pass

        self.httpd = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.url = f"http://127.0.0.1:{self.httpd.server_address[1]}/mirror/"
        self.thread = threading.Thread(target=self.httpd.serve_forever, daemon=True)
        self.thread.start()

    def close(self):
        self.httpd.shutdown()
        self.httpd.server_close()


@pytest.fixture(scope="module")
def subset():
    """(registry entries, URL path -> bytes): the DIRECT files as they are, and CONVERTED served
    as a PNG made from the copy's JPEG (the upstream PNG itself is not in the copy)."""
    copy = footage.data_dir()
    by_path = {e["path"]: e for e in footage.registry_files()}
    entries, content = [], {}
    for path in DIRECT:
        entry = dict(by_path[path])
        entries.append(entry)
        content["mirror/" + urllib.parse.unquote(entry["url"])] = (copy / path).read_bytes()
    png = cv2.imencode(".png", cv2.imread(str(copy / CONVERTED), cv2.IMREAD_COLOR))[1].tobytes()
    entry = dict(by_path[CONVERTED], sha256=sha256(png))
    assert "%20" in entry["url"] and entry["convert"] == footage.PNG_TO_JPEG_Q95
    entries.append(entry)
    content["mirror/" + urllib.parse.unquote(entry["url"])] = png
    return entries, content


@pytest.fixture
def server(subset):
    srv = FootageServer(subset[1])
    yield srv
    srv.close()


@pytest.fixture
def layout(tmp_path, subset):
    """Paths for one fetch: the subset's registry file, an absent shared copy, an empty cache."""
    registry = tmp_path / "registry.json"
    registry.write_text(json.dumps({"base_url": "http://unused.invalid/", "files": subset[0]}))
    return registry, tmp_path / "no-shared", tmp_path / "cache" / "softtrack" / "data"


def url_of(entries, path):
    return "mirror/" + urllib.parse.unquote(next(e["url"] for e in entries if e["path"] == path))


def run_footage(layout, *args, base_url=None, env_extra=None):
    """`python -m softtrack.footage ARGS` on the subset, as a user (or make) would run it."""
    registry, shared, cache = layout
    env = {k: v for k, v in os.environ.items() if k not in (footage.ENV_DATA, footage.ENV_MIRROR)}
    env.update(env_extra or {})
    command = [sys.executable, "-m", "softtrack.footage", *args, "--registry", str(registry),
               "--shared", str(shared), "--cache", str(cache), "--retries", "1"]
    if base_url:
        command += ["--base-url", base_url]
    return subprocess.run(command, capture_output=True, text=True, timeout=120, env=env)


def files_under(root: Path):
    return sorted(str(p.relative_to(root)) for p in root.rglob("*") if p.is_file())


def assert_good_copy(cache, entries):
    assert footage.first_problem(cache, entries) is None
    for entry in entries:
        if "convert" not in entry:
            assert footage.sha256_of(cache / entry["path"]) == entry["sha256"]


# --- the committed registry ------------------------------------------------------------------

def test_committed_registry_matches_the_copy_in_use():
    copy = footage.data_dir()
    entries = footage.registry_files()
    # Every file of the copy is in the registry (else a clone that fetches would lack it), once.
    footage_files = [f for f in files_under(copy)
                     if f not in ("README.md", "sources.json") and not f.startswith(".")]
    assert sorted(e["path"] for e in entries) == footage_files
    for entry in entries:
        digest = footage.sha256_of(copy / entry["path"])
        if "convert" in entry:
            # The copy's own JPEG: the registry keeps its hash (a fetched one may differ).
            assert digest == entry["copy_sha256"] or copy != footage.SHARED_DIR, entry["path"]
            assert cv2.imread(str(copy / entry["path"])) is not None, entry["path"]
        else:
            assert digest == entry["sha256"], entry["path"]
    sources = copy / "sources.json"
    if sources.is_file():  # the registry is what tools/make_footage_registry.py writes from it
        expected = footage.registry_from_sources(json.loads(sources.read_text()))
        assert json.loads(footage.REGISTRY_PATH.read_text()) == expected


def test_registry_urls_are_pinned_and_encoded():
    for entry in footage.registry_files():
        owner, repo, commit, rest = entry["url"].split("/", 3)
        assert len(commit) == 40 and int(commit, 16) >= 0
        assert " " not in entry["url"] and urllib.parse.quote(urllib.parse.unquote(rest)) == rest


# --- the resolver ------------------------------------------------------------------------------

def test_softtrack_data_is_used_alone(tmp_path, subset):
    entries = subset[0]
    copy = footage.data_dir()
    with pytest.raises(footage.FootageError, match=r"SOFTTRACK_DATA=.*not a complete copy"):
        footage.resolve({footage.ENV_DATA: str(tmp_path)}, entries, shared=copy, cache=copy)
    assert footage.resolve({footage.ENV_DATA: str(copy)}, entries, shared=tmp_path) == copy


def test_shared_copy_first_then_the_cache(tmp_path, subset):
    entries = subset[0]
    copy = footage.data_dir()
    assert footage.resolve({}, entries, shared=copy, cache=copy / "nothing") == copy
    assert footage.resolve({}, entries, shared=tmp_path / "none", cache=copy) == copy
    with pytest.raises(footage.FootageError, match=r"test footage not found: no complete copy in .* or in the cache .*make footage"):
        footage.resolve({}, entries, shared=tmp_path / "none", cache=tmp_path / "cache")


def test_fetch_with_a_complete_shared_copy_writes_nothing(layout, subset, server):
    registry, _, cache = layout
    copy = footage.data_dir()
    before = files_under(copy)
    result = run_footage((registry, copy, cache), "fetch", base_url=server.url)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == f"footage: complete copy in {copy}"
    assert not cache.exists() and server.requests == [] and files_under(copy) == before


def test_no_complete_copy_stops_pytest_with_one_line_and_exit_2(tmp_path):
    result = subprocess.run(
        # --collect-only: the check comes before collection, and a broken one must not run this
        # test again inside itself
        [sys.executable, "-m", "pytest", "-q", "--collect-only", "-p", "no:cacheprovider",
         str(Path(__file__))],
        capture_output=True, text=True, timeout=120, cwd=REPO,
        env=dict(os.environ, **{footage.ENV_DATA: str(tmp_path)}))
    assert result.returncode == 2
    lines = [line for line in (result.stdout + result.stderr).splitlines() if line.strip()]
    assert len(lines) == 1 and f"softtrack: error: SOFTTRACK_DATA={tmp_path} is not a complete" \
        " copy of the test footage (cholec_clip/bbox_video3.json: missing)" in lines[0], lines


# --- the fetch, end to end ---------------------------------------------------------------------

def test_complete_fetch_from_a_mirror(layout, subset, server):
    entries = subset[0]
    registry, shared, cache = layout
    result = run_footage(layout, "fetch", env_extra={footage.ENV_MIRROR: server.url})
    assert result.returncode == 0, result.stderr
    assert result.stdout.splitlines()[-1] == f"footage: fetched {len(entries)} files;" \
                                             f" complete copy in {cache}"
    assert_good_copy(cache, entries)
    assert files_under(cache) == sorted(e["path"] for e in entries)  # nothing else left
    # The da Vinci frame: the upstream PNG as JPEG quality 95 under the copy's name, close to the
    # copy's JPEG (one more JPEG generation: not the same bytes).
    assert (cache / CONVERTED).read_bytes()[:3] == b"\xff\xd8\xff"  # JPEG, not the PNG renamed
    fetched = cv2.imread(str(cache / CONVERTED)).astype(int)
    original = cv2.imread(str(footage.data_dir() / CONVERTED)).astype(int)
    assert fetched.shape == original.shape == (512, 640, 3)
    assert np.abs(fetched - original).mean() < 2.0
    assert footage.resolve({}, entries, shared=shared, cache=cache) == cache
    # A second fetch finds the copy complete and asks the server for nothing.
    server.requests.clear()
    again = run_footage(layout, "fetch", base_url=server.url)
    assert again.returncode == 0 and server.requests == []
    assert again.stdout.strip() == f"footage: complete copy in {cache}"


def test_corrupted_cached_file_is_refused_and_fetched_again(layout, subset, server):
    entries = subset[0]
    _, shared, cache = layout
    assert run_footage(layout, "fetch", base_url=server.url).returncode == 0
    (cache / DIRECT[2]).write_bytes(b"\x89PNG not really")
    (cache / CONVERTED).write_bytes(b"\xff\xd8 not really")
    with pytest.raises(footage.FootageError, match=f"{DIRECT[2]}: sha256 mismatch"):
        footage.resolve({}, entries, shared=shared, cache=cache)
    (cache / DIRECT[2]).unlink()
    (cache / DIRECT[2]).write_bytes((footage.data_dir() / DIRECT[2]).read_bytes()[:-1])
    server.requests.clear()
    result = run_footage(layout, "fetch", base_url=server.url)
    assert result.returncode == 0, result.stderr
    assert sorted(server.requests) == sorted([url_of(entries, DIRECT[2]),
                                              url_of(entries, CONVERTED)])
    assert_good_copy(cache, entries)


def test_corrupt_download_is_refused(layout, subset, server):
    entries = subset[0]
    _, _, cache = layout
    server.faults[url_of(entries, DIRECT[0])] = "corrupt"
    result = run_footage(layout, "fetch", base_url=server.url)
    assert result.returncode == 2
    assert result.stderr.splitlines() == [
        f"softtrack: error: test footage not fetched: {DIRECT[0]}: sha256 mismatch: corrupt, or"
        f" not the pinned file ({server.url}{entries[0]['url']}); {footage.HELP}"]
    assert server.requests.count(url_of(entries, DIRECT[0])) == 2  # tried again once (--retries)
    assert not (cache / DIRECT[0]).exists()
    assert DIRECT[0] not in files_under(cache) and not (cache / footage.STAGING).exists()
    del server.faults[url_of(entries, DIRECT[0])]
    assert run_footage(layout, "fetch", base_url=server.url).returncode == 0
    assert_good_copy(cache, entries)
    assert not (cache / footage.FAILURE_RECORD).exists()


def test_missing_file_is_one_line_in_setup_and_in_test(layout, subset, server):
    entries = subset[0]
    missing = url_of(entries, DIRECT[1])
    server.faults[missing] = "missing"
    line = (f"test footage not fetched: {DIRECT[1]}: HTTP 404 Not Found"
            f" ({server.url}{entries[1]['url']}); {footage.HELP}")
    fetch = run_footage(layout, "fetch", base_url=server.url)
    assert (fetch.returncode, fetch.stderr.splitlines()) == (2, [f"softtrack: error: {line}"])
    setup = run_footage(layout, "fetch", "--setup", base_url=server.url)
    assert (setup.returncode, setup.stderr.splitlines()) == (0, [f"softtrack: warning: {line}"])
    check = run_footage(layout, "check")  # what `make test` runs first
    assert (check.returncode, check.stderr.splitlines()) == (2, [f"softtrack: error: {line}"])
    assert check.stdout == ""
    # The other files were fetched and stay; the next fetch asks only for the missing one.
    _, _, cache = layout
    assert footage.first_problem(cache, entries) == f"{DIRECT[1]}: missing"
    del server.faults[missing]
    server.requests.clear()
    assert run_footage(layout, "fetch", base_url=server.url).returncode == 0
    assert server.requests == [missing]
    check = run_footage(layout, "check")
    assert (check.returncode, check.stderr) == (0, "")


def test_interrupted_download_leaves_no_partial_file(layout, subset, server):
    entries = subset[0]
    _, _, cache = layout
    big = url_of(entries, DIRECT[2])
    server.faults[big] = "cut"
    result = run_footage(layout, "fetch", base_url=server.url)
    assert result.returncode == 2
    assert result.stderr.splitlines() == [
        f"softtrack: error: test footage not fetched: {DIRECT[2]}: the download was cut off"
        f" ({server.url}{entries[2]['url']}); {footage.HELP}"]
    assert server.requests.count(big) == 2
    # Only whole, checked files and the failure's record: no partial file, no temporary one.
    assert files_under(cache) == sorted([footage.FAILURE_RECORD] + [
        e["path"] for e in entries if e["path"] != DIRECT[2]])


def test_download_cut_once_is_retried(layout, subset, server):
    entries = subset[0]
    server.faults[url_of(entries, CONVERTED)] = "cut_once"
    result = run_footage(layout, "fetch", base_url=server.url)
    assert result.returncode == 0, result.stderr
    assert server.requests.count(url_of(entries, CONVERTED)) == 2
    assert_good_copy(layout[2], entries)


def test_git_lfs_pointer_is_refused_at_once(layout, subset, server):
    entries = subset[0]
    pointer = url_of(entries, DIRECT[3])
    server.faults[pointer] = "lfs"
    result = run_footage(layout, "fetch", base_url=server.url)
    assert result.returncode == 2
    assert f"{DIRECT[3]}: a Git LFS pointer came instead of the file" in result.stderr
    assert len(result.stderr.splitlines()) == 1 and server.requests.count(pointer) == 1
    assert not (layout[2] / DIRECT[3]).exists()
