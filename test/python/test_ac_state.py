"""The persisted active-constraint definition (softtrack.ros.ac_state, no ROS needed): what a
restarted tracker node restores, and the one-line errors of a state it cannot use."""

import json

import numpy as np
import pytest

from softtrack.ros.ac_state import ConstraintStore, StateError, fit_to_size


@pytest.fixture
def frame_and_polygon(panning_sequence):
    return panning_sequence.frames[0].copy(), np.asarray(panning_sequence.truth[0], float)


def test_round_trip_keeps_polygon_frame_and_session(tmp_path, frame_and_polygon):
    frame, poly = frame_and_polygon
    store = ConstraintStore(tmp_path / "state", "/softtrack")
    assert store.load() is None  # nothing persisted yet
    store.save(poly, frame, "run-1", "service")
    saved = ConstraintStore(tmp_path / "state", "/softtrack").load()  # as a restarted node reads it
    np.testing.assert_allclose(saved.polygon, poly)
    assert np.array_equal(saved.frame, frame)  # PNG: lossless
    assert saved.size == (frame.shape[1], frame.shape[0])
    assert (saved.session, saved.source) == ("run-1", "service")


def test_a_new_definition_replaces_the_old_one(tmp_path, frame_and_polygon):
    frame, poly = frame_and_polygon
    store = ConstraintStore(tmp_path, "softtrack")
    store.save(poly, frame, "run-1", "initial_polygon")
    store.save(poly * 0.5, frame[::-1].copy(), "run-1", "service")
    saved = store.load()
    np.testing.assert_allclose(saved.polygon, poly * 0.5)
    assert np.array_equal(saved.frame, frame[::-1])
    assert len(list(tmp_path.glob("softtrack-*.png"))) == 1  # the old frame is gone
    assert not list(tmp_path.glob(".*tmp"))  # no temporary file left behind


def test_nodes_of_other_names_keep_their_own_state(tmp_path, frame_and_polygon):
    frame, poly = frame_and_polygon
    ConstraintStore(tmp_path, "/left/softtrack").save(poly, frame, "r", "service")
    ConstraintStore(tmp_path, "/right/softtrack").save(poly * 0.5, frame, "r", "service")
    np.testing.assert_allclose(ConstraintStore(tmp_path, "/left/softtrack").load().polygon, poly)


def test_an_interrupted_save_leaves_the_previous_definition(tmp_path, frame_and_polygon):
    frame, poly = frame_and_polygon
    store = ConstraintStore(tmp_path, "softtrack")
    store.save(poly, frame, "run-1", "service")
    # a crash after the new frame was written but before the JSON was renamed over the old one
    (tmp_path / "softtrack-0123456789abcdef.png").write_bytes(b"\x89PNG half")
    (tmp_path / ".softtrack.json.999.tmp").write_text("{")
    np.testing.assert_allclose(store.load().polygon, poly)


def _edit(**fields):
    """A damage that changes fields of the stored record (None: remove the field)."""
    def damage(directory, record):
        for k, v in fields.items():
            record.pop(k) if v is None else record.__setitem__(k, v)
        directory.joinpath("softtrack.json").write_text(json.dumps(record))
    return damage


@pytest.mark.parametrize("damage, words", [
    (lambda d, rec: d.joinpath("softtrack.json").write_text("{not json"), "unreadable"),
    (lambda d, rec: d.joinpath("softtrack.json").write_text("[1, 2]"), "not a softtrack state file"),
    (_edit(polygon=[[0, 0], [1e9, 0], [0, 5]]), "outside"),
    (_edit(polygon=[[0, 0], [float("nan"), 3], [3, 3]]), "non-finite"),
    (_edit(image_size=None), "missing or malformed"),
    (_edit(frame="../../../etc/passwd"), "not one this node writes"),
    (_edit(frame="softtrack-ffffffffffffffff.png"), "unreadable"),
    (lambda d, rec: d.joinpath(rec["frame"]).write_bytes(b"\x89PNG truncated"), "checksum"),
    (_edit(image_size=[320, 180]), "outside"),
])
def test_an_unusable_state_is_one_clear_error(tmp_path, frame_and_polygon, damage, words):
    frame, poly = frame_and_polygon
    store = ConstraintStore(tmp_path, "softtrack")
    store.save(poly, frame, "run-1", "service")
    damage(tmp_path, json.loads(store.json_path.read_text()))
    with pytest.raises(StateError, match=words) as err:
        store.load()
    assert "\n" not in str(err.value)


def test_an_unwritable_state_dir_raises_oserror(tmp_path, frame_and_polygon):
    frame, poly = frame_and_polygon
    (tmp_path / "file").write_text("")
    with pytest.raises(OSError):
        ConstraintStore(tmp_path / "file", "softtrack").save(poly, frame, "r", "service")


def test_fit_to_size_rescales_the_same_aspect_and_refuses_another(tmp_path, frame_and_polygon):
    frame, poly = frame_and_polygon
    store = ConstraintStore(tmp_path, "softtrack")
    store.save(poly, frame, "r", "service")
    saved = store.load()
    same_frame, same_poly = fit_to_size(saved, saved.size)
    assert same_frame is saved.frame and same_poly is saved.polygon
    h, w = frame.shape[:2]
    half_frame, half_poly = fit_to_size(saved, (w // 2, h // 2))
    assert half_frame.shape[:2] == (h // 2, w // 2)
    np.testing.assert_allclose(half_poly, poly * 0.5, atol=0.5)
    assert half_poly.max(axis=0)[0] <= w // 2 - 1 and half_poly.max(axis=0)[1] <= h // 2 - 1
    with pytest.raises(StateError, match="aspect ratio"):
        fit_to_size(saved, (w // 2, w // 2))
