"""The README's core API example runs as written and does what its comments say."""

import re
from pathlib import Path

import numpy as np

README = Path(__file__).resolve().parents[2] / "README.md"


def test_readme_core_example_runs_and_bends_the_elbow():
    text = README.read_text(encoding="utf-8")
    match = re.search(r"## The core library\n\n```python\n(.*?)```", text, re.DOTALL)
    assert match, "README has no core API example under '## The core library'"
    namespace: dict = {}
    exec(compile(match.group(1), str(README), "exec"), namespace)  # noqa: S102 (the README is ours)
    positions = namespace["positions"]
    assert positions.shape == (3, 3, 3)
    np.testing.assert_allclose(positions[0], [[0, 0.5, 0], [0, 2, 0], [0.1, 2, 0]], atol=1e-12)
    # at t=1 the lower bone is turned 90 degrees about Z at the elbow (0, 1, 0): (0, 2, 0) -> (-1, 1, 0)
    np.testing.assert_allclose(positions[-1, 1], [-1, 1, 0], atol=1e-12)
    center, radius = namespace["center"], namespace["radius"]
    assert np.all(np.linalg.norm(positions[-1] - center, axis=1) <= radius + 1e-12)
