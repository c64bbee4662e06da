"""Scoring of tracker output against ground truth, baseline trackers and the benchmark suite.

* :mod:`.records`: reading and validating ``OUT.jsonl`` (tracker output) and ``GT.jsonl``.
* :mod:`.metrics`: Jaccard of polygons, confusion tables, phase runs, recovery times.
* :mod:`.evaluate`: all figures of one OUT/GT pair as one JSON-ready dictionary.
* :mod:`.report`, :mod:`.plots`: readable tables, ``report.md`` and the PNG figures.
* :mod:`.baselines`: trackers of other designs (LK + homography, CSRT) in the same OUT format.
* :mod:`.suite`: simulate -> track -> evaluate over the scenarios and methods, with the targets.
* :mod:`.cli`: ``softtrack evaluate``, ``softtrack suite``, ``softtrack baseline``.
"""
