"""
Fixtures that several test files share (plain settings and helper classes: ``tests/helpers.py``).

``one_thread`` runs torch on one intra-op thread: the tiny networks of the tests gain nothing from more, and on a
loaded 2-core machine they lose a lot. A test asks for it by name (``def test_x(one_thread)``); a whole file takes it
for every test with ``pytestmark = pytest.mark.usefixtures("one_thread")``, or, so that its module-scoped fixtures
(trained models) run on one thread too, with ``usefixtures("one_thread_per_module")``.
"""

import contextlib
from collections.abc import Iterator

import pytest


@contextlib.contextmanager
def _torch_threads(n: int) -> Iterator[None]:
    import torch as th  # here, not at the top: a test file that never asks for the fixture does not import torch

    threads = th.get_num_threads()
    th.set_num_threads(n)
    try:
        yield
    finally:
        th.set_num_threads(threads)


@pytest.fixture
def one_thread() -> Iterator[None]:
    """Torch on one thread for one test; the previous thread count after it."""
    with _torch_threads(1):
        yield


@pytest.fixture(scope="module")
def one_thread_per_module() -> Iterator[None]:
    """Torch on one thread from the first test of a file to its end (module-scoped fixtures included)."""
    with _torch_threads(1):
        yield
