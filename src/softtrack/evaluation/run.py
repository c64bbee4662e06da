"""Scoring one tracker output against its ground truth: what ``softtrack evaluate`` and the suite
both run (the suite imports it from here, below the command line, so that neither imports the other)."""

from __future__ import annotations

from pathlib import Path

from softtrack.cli import UserError


def infer_image_size(gt_path: Path):
    """(width, height) of the first image in ``left/`` next to GT.jsonl (the simulator's layout),
    or None."""
    import cv2

    from softtrack.frames import IMAGE_SUFFIXES

    folder = gt_path.parent / "left"
    if not folder.is_dir():
        return None
    images = sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    if not images:
        return None
    image = cv2.imread(str(images[0]), cv2.IMREAD_UNCHANGED)
    if image is None:
        return None
    return int(image.shape[1]), int(image.shape[0])


def run_evaluation(out_path, gt_path, every=1, image_size=None, report_dir=None, title=None):
    """Load, score, and optionally write report.md and the plots; returns the result dict."""
    from .evaluate import evaluate, frame_table, time_series
    from .records import load_gt, load_out

    gt_path, out_path = Path(gt_path), Path(out_path)
    gt = load_gt(gt_path)
    out = load_out(out_path)
    if image_size is None:
        image_size = infer_image_size(gt_path)
        if image_size is None:
            raise UserError(f"image size unknown (no images in {gt_path.parent / 'left'}):"
                            " pass --image-size WIDTHxHEIGHT")
    rows = frame_table(out, gt, image_size)
    result = evaluate(out, gt, every=every, image_size=image_size, rows=rows)
    result["inputs"].update(out=str(out_path), gt=str(gt_path))
    if report_dir is not None:
        from .plots import write_plots
        from .report import format_markdown

        report_dir = Path(report_dir)
        title = title or out_path.stem
        plots = write_plots(time_series(out, rows), result["phases"]["tracking_runs"],
                            report_dir, title)
        (report_dir / "report.md").write_text(format_markdown(result, title, plots))
        result["inputs"]["report"] = str(report_dir / "report.md")
    return result
