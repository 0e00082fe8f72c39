"""Every docstring example (``>>>``) in the packages runs and prints what it says.

One test per docstring. An example that mentions MetaWorld needs the ``[metaworld]`` extra: it is
skipped without it and runs in that venv (``.ci/run``: ``-k needs_metaworld``).
"""

from __future__ import annotations

import doctest
import importlib
import importlib.util
import pkgutil

import pytest

PACKAGES = ("mvp_tr", "encoders", "tasks", "recipes")
HAVE_METAWORLD = importlib.util.find_spec("metaworld") is not None


def _docstrings():
    finder = doctest.DocTestFinder(exclude_empty=True)
    for package in PACKAGES:
        pkg = importlib.import_module(package)
        names = [package] + [m.name for m in pkgutil.walk_packages(pkg.__path__, package + ".")]
        for name in names:
            for test in finder.find(importlib.import_module(name), name):
                if test.examples:
                    needs = any("metaworld" in ex.source.lower() for ex in test.examples)
                    yield pytest.param(test, id=test.name + ("-needs_metaworld" if needs else ""),
                                       marks=[pytest.mark.skipif(needs and not HAVE_METAWORLD,
                                                                 reason="needs the [metaworld] extra")])


@pytest.mark.parametrize("test", list(_docstrings()))
def test_docstring_example(test):
    runner = doctest.DocTestRunner(optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE)
    out = []
    result = runner.run(test, out=out.append, clear_globs=True)
    assert result.failed == 0, "".join(out)
