"""The README's tour runs as written and prints what it says."""

import pathlib
import re

import numpy as np

README = pathlib.Path(__file__).resolve().parents[1] / "README.md"


def test_readme_tour_runs(capsys):
    code = re.findall(r"```python\n(.*?)```", README.read_text(), re.S)[0]
    scope: dict = {}
    exec(compile(code, str(README), "exec"), scope)
    assert round(float(scope["A"]), 6) == 12.556699  # the value the README quotes
    np.testing.assert_allclose(np.asarray(scope["vals"])[1:4], 2.0, rtol=1e-3)
    z = scope["z"]
    assert np.abs(np.asarray(scope["u"]) - z / 2).max() < 0.01
    assert "triangles_mean" in capsys.readouterr().out  # rings.stats() was printed
    assert abs(float(scope["d"][scope["south"]]) / np.pi - 1) < 0.01
    length = np.linalg.norm(np.diff(scope["path"], axis=0), axis=1).sum()
    assert abs(length / np.pi - 1) < 1e-4
