"""The command-line tools show the project's messages, not libraries' INFO diagnostics."""

import logging

import pytest

from experiments.common import setup_logging


@pytest.fixture
def clean_logging():
    names = ("egovel_jax", "experiments", "bench", "jax._src.xla_bridge", "absl", "")
    saved = {n: logging.getLogger(n).level for n in names}
    handlers = logging.getLogger().handlers[:]
    yield
    for n, level in saved.items():
        logging.getLogger(n).setLevel(level)
    logging.getLogger().handlers[:] = handlers


def test_setup_logging_keeps_library_info_quiet(clean_logging):
    logging.getLogger().setLevel(logging.NOTSET)
    setup_logging()
    # jax's "Unable to initialize backend 'tpu'" and orbax's per-file lines are INFO.
    assert not logging.getLogger("jax._src.xla_bridge").isEnabledFor(logging.INFO)
    assert not logging.getLogger("absl").isEnabledFor(logging.INFO)
    assert logging.getLogger("absl").isEnabledFor(logging.WARNING)
    for name in ("egovel_jax.fusion", "experiments.check_conventions"):
        assert logging.getLogger(name).isEnabledFor(logging.INFO)
        assert not logging.getLogger(name).isEnabledFor(logging.DEBUG)
