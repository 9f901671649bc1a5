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


def test_setup_logging_replaces_a_root_handler_a_library_installed(clean_logging):
    """orbax's import logs through absl, which installs Python's default root handler first."""
    logging.getLogger().handlers[:] = []
    logging.basicConfig()  # what the first module-level logging.log call does
    setup_logging()
    (handler,) = logging.getLogger().handlers
    record = logging.LogRecord("egovel_jax.fusion", logging.INFO, __file__, 1, "hello", (), None)
    assert handler.format(record) == "INFO egovel_jax.fusion: hello"
