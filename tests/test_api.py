"""The README's "From Python" section runs as written (the public API of ``dms_ray``)."""

from __future__ import annotations

import doctest
from pathlib import Path

import pytest

README = Path(__file__).resolve().parent.parent / "README.md"


def test_the_readme_python_examples_run():
    result = doctest.testfile(str(README), module_relative=False, verbose=False,
                              optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE)
    assert result.attempted >= 10 and result.failed == 0, result


def test_the_api_names_resolve_and_stay_lazy():
    import subprocess
    import sys

    code = ("import sys, dms_ray; assert 'torch' not in sys.modules; "
            "print(all(callable(getattr(dms_ray, n)) for n in dms_ray.__all__))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "True"
    import dms_ray

    assert sorted(dms_ray.__all__) == sorted(dms_ray._API)
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        dms_ray.nope  # noqa: B018
