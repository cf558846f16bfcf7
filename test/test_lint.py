"""Linters as in the ament_python template (ament_flake8, ament_pep257), marked ``linter``.

flake8 runs with the project's configuration (setup.cfg [flake8]: ament's, at 120 columns);
pep257 with ament's convention, except that a docstring's summary starts on its first line
(D212, PEP 257's own layout, which the code base follows) rather than on the second (D213).
"""

from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PATHS = [str(ROOT / p) for p in ("tet_adaptive_ros", "launch", "bench", "test", "setup.py")]
PEP257_IGNORE = ["D100", "D101", "D102", "D103", "D104", "D105", "D106", "D107", "D203", "D213", "D404"]


@pytest.mark.linter
@pytest.mark.flake8
def test_flake8():
    main_with_errors = pytest.importorskip("ament_flake8.main").main_with_errors
    pytest.importorskip("flake8")
    rc, errors = main_with_errors(argv=["--config", str(ROOT / "setup.cfg")] + PATHS)
    assert rc == 0, "Found %d code style errors / warnings:\n" % len(errors) + "\n".join(errors)


@pytest.mark.linter
@pytest.mark.pep257
def test_pep257():
    main = pytest.importorskip("ament_pep257.main").main
    pytest.importorskip("pydocstyle")
    rc = main(argv=["--ignore"] + PEP257_IGNORE + ["--"] + PATHS)
    assert rc == 0, "Found code style errors / warnings"
