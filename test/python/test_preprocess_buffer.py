import cv2
import numpy as np
import pytest

from softtrack.config import TrackerConfig
from softtrack.features import FeatureSet, detect, make_detector
from softtrack.model_buffer import ModelBuffer, make_template
from softtrack.preprocess import clahe_lab, enhanced_edges, equalized_gray, preprocess
from softtrack.synthetic import tissue_image

CFG = TrackerConfig()


def test_preprocess_halves_and_equalizes_a_real_frame():
    frame = tissue_image()
    p = preprocess(frame, CFG, with_edges=True)
    assert p.gray.shape == (frame.shape[0] // 2, frame.shape[1] // 2) and p.gray.dtype == np.uint8
    # histogram equalization spreads the gray levels over the full range
    assert p.gray.min() <= 5 and p.gray.max() >= 250
    # enhanced edges are the gray image on the Canny mask, zero elsewhere
    on = p.edges > 0
    assert 0.01 < on.mean() < 0.5
    assert np.array_equal(p.edges[on], p.gray[on])


def test_gray_enhancement_is_close_to_the_thesis_colour_enhancement():
    """The one-channel enhancements (``enhance_on``) of the gray image or of Lab's L instead of the
    colour image (Lab CLAHE, three-channel gamma and blur): the equalized images LK tracks must
    nearly agree with the thesis's."""
    frame = tissue_image()
    thesis = preprocess(frame, TrackerConfig.preset("thesis")).gray.astype(float)
    for channel in ("gray", "lightness"):
        fast = preprocess(frame, TrackerConfig(enhance_on=channel)).gray.astype(float)
        assert np.corrcoef(thesis.ravel(), fast.ravel())[0, 1] > 0.95
        assert np.median(np.abs(thesis - fast)) < 10
    with pytest.raises(ValueError, match="enhance_on"):
        TrackerConfig(enhance_on="lab").validate()


def test_colour_enhancement_is_the_textbook_sequence_pixel_for_pixel():
    """clahe_lab and equalized_gray copy Lab's L out and back and apply the gamma in place (for
    speed): on a real frame, the same pixels as CLAHE on the strided channel view, then gamma,
    blur, gray and equalization each into a new image."""
    color = cv2.resize(tissue_image(), None, fx=CFG.scale, fy=CFG.scale, interpolation=cv2.INTER_AREA)
    lab = cv2.cvtColor(color, cv2.COLOR_BGR2LAB)
    lab[:, :, 0] = cv2.createCLAHE(CFG.clahe_clip_limit, (CFG.clahe_tiles,) * 2).apply(lab[:, :, 0])
    textbook = cv2.cvtColor(lab, cv2.COLOR_LAB2BGR)
    assert np.array_equal(clahe_lab(color, CFG.clahe_clip_limit, CFG.clahe_tiles), textbook)
    lut = np.clip(((np.arange(256) / 255.0) ** CFG.gamma) * 255.0 + 0.5, 0, 255).astype(np.uint8)
    blurred = cv2.GaussianBlur(cv2.LUT(textbook, lut), (CFG.gaussian_ksize,) * 2, 0)
    expected = cv2.equalizeHist(cv2.cvtColor(blurred, cv2.COLOR_BGR2GRAY))
    assert np.array_equal(equalized_gray(color, CFG), expected)
    assert not np.array_equal(equalized_gray(color, CFG.replace(gamma=1.0)), expected)


def test_canny_thresholds_are_relative_to_the_strongest_gradient():
    img = np.zeros((100, 100), np.uint8)
    img[:, 50:] = 200
    img[40:60, 70:80] = 205  # a weak step: 5/200 of the strong one, below the low threshold
    edges = enhanced_edges(img, 0.0313, 0.0783)
    cols = np.nonzero(edges.any(axis=0))[0]
    assert set(cols) <= {48, 49, 50, 51}  # only the strong step
    assert not edges[:, 65:85].any()
    # scaling the image does not change which edges are found
    assert np.array_equal(edges > 0, enhanced_edges((img // 2), 0.0313, 0.0783) > 0)


def test_features_only_inside_the_mask():
    p = preprocess(tissue_image(), CFG, with_edges=True)
    mask = np.zeros_like(p.gray)
    mask[100:250, 200:400] = 255
    fs = detect(make_detector(CFG), p.edges, mask)
    assert len(fs) > 20
    assert np.all((fs.points[:, 0] >= 199) & (fs.points[:, 0] <= 400))
    assert np.all((fs.points[:, 1] >= 99) & (fs.points[:, 1] <= 250))
    top = fs.strongest(10)
    assert len(top) == 10 and top.responses.min() >= np.sort(fs.responses)[-10]


def _template(n, response, frame):
    fs = FeatureSet(np.zeros((n, 2), np.float32), np.full(n, response, np.float32),
                    np.zeros((n, 61), np.uint8))
    return make_template(fs, np.array([[0, 0], [1, 0], [0, 1]], float), frame, "tracking", CFG)


def test_model_buffer_groups_and_replacement_rules():
    buf = ModelBuffer(CFG)
    assert buf.capacity == 13
    buf.set_surgeon(_template(50, 1.0, 0))
    # a frame with 70 % live trackers may only enter "latest"
    assert buf.offer_tracking(_template(500, 9.0, 1), 0.70) == ["latest"]
    # at 80 %: strongest response and latest, not most features
    assert buf.offer_tracking(_template(500, 9.0, 2), 0.80) == ["strongest_response", "latest"]
    # at 90 %: every group
    assert set(buf.offer_tracking(_template(100, 2.0, 3), 0.90)) == {
        "most_features", "strongest_response", "latest"}
    # at 65 % exactly: none ("more than 65 %")
    assert buf.offer_tracking(_template(999, 99.0, 4), 0.65) == []
    for f in range(5, 8):
        buf.offer_tracking(_template(200 + f, 1.0, f), 0.9)
    groups = buf.groups()
    assert [t.frame for t in groups["latest"]] == [5, 6, 7]  # the 3 latest
    assert sorted(t.n_features for t in groups["most_features"]) == [205, 206, 207]  # 100 replaced
    assert sorted(t.frame for t in groups["strongest_response"]) == [2, 3, 5]  # a tie does not replace
    assert groups["surgeon"][0].frame == 0  # never replaced
    # re-initializations: the 3 most reliable
    for f, rel in zip(range(10, 15), (0.7, 0.9, 0.65, 0.95, 0.8)):
        t = make_template(_template(60, 1, f).features, np.eye(3)[:, :2], f, "reinit", CFG, rel)
        buf.offer_reinit(t)
    assert sorted(t.reliability for t in buf.groups()["best_reinit"]) == [0.8, 0.9, 0.95]
    assert len(buf) <= 13
    # a new surgeon definition empties the buffer
    buf.set_surgeon(_template(50, 1.0, 20))
    assert len(buf) == 1


def test_corners_cropped_to_the_mask_are_opencvs_corners():
    from softtrack.features import shi_tomasi_corners

    gray = cv2.cvtColor(cv2.resize(tissue_image(), (640, 360)), cv2.COLOR_BGR2GRAY)
    mask = np.zeros_like(gray)
    cv2.circle(mask, (300, 180), 60, 255, -1)
    expected = cv2.goodFeaturesToTrack(gray, 150, 0.01, 5, mask=mask).reshape(-1, 2)
    got = shi_tomasi_corners(gray, 150, 5, mask)
    assert len(got) == len(expected) > 50
    assert np.allclose(np.sort(got, axis=0), np.sort(expected, axis=0))
    assert len(shi_tomasi_corners(gray, 150, 5, np.zeros_like(gray))) == 0


def test_model_buffer_keeps_only_templates_fewer_hops_away_than_the_bound():
    from dataclasses import replace

    def hops(t, n):
        return replace(t, hops=n, id=t.id + 10_000 * n)

    buf = ModelBuffer(CFG.replace(max_refind_hops=2))
    buf.set_surgeon(_template(50, 1.0, 0))
    assert buf.offer_tracking(hops(_template(500, 9.0, 1), 1), 0.9)  # one re-find away: kept
    assert buf.offer_tracking(hops(_template(900, 99.0, 2), 2), 0.9) == []  # as far as the bound
    assert not buf.offer_reinit(hops(_template(900, 99.0, 3), 2))
    assert buf.offer_reinit(hops(_template(60, 1.0, 4), 1))
    assert sorted(t.hops for t in buf.templates()) == [0, 1, 1]
    unbounded = ModelBuffer(CFG.replace(max_refind_hops=0))
    assert unbounded.offer_tracking(hops(_template(500, 9.0, 1), 7), 0.9)
    assert unbounded.offer_reinit(hops(_template(60, 1.0, 4), 7))
