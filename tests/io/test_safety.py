"""uq4r.io.safety: SIGTERM becomes exit 143 even when a library mangles the exit it raises."""

from __future__ import annotations

import os
import signal
import time

import pytest

from uq4r.io import safety


def _sleep_then_fail_in_cleanup() -> None:
    """What OmegaConf did in CI: the SystemExit lands in a half-built node and its clean-up raises."""
    try:
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(5)  # the handler's SystemExit interrupts this
    finally:
        raise AttributeError("'NoneType' object has no attribute '_invalidate_flags_cache'")


def test_sigterm_is_exit_143_even_if_a_clean_up_replaces_the_exit():
    prev = signal.getsignal(signal.SIGTERM)
    with pytest.raises(SystemExit) as info, safety.sigterm_as_exit():
        _sleep_then_fail_in_cleanup()
    assert info.value.code == 143
    assert isinstance(info.value.__cause__, AttributeError)  # the mangled error stays visible as the cause
    assert signal.getsignal(signal.SIGTERM) is prev  # the handler is restored


def test_errors_without_a_sigterm_pass_through_unchanged():
    with pytest.raises(AttributeError, match="plain"), safety.sigterm_as_exit():
        raise AttributeError("plain")


def test_the_plain_sigterm_exit_is_kept():
    with pytest.raises(SystemExit) as info, safety.sigterm_as_exit():
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(5)
    assert info.value.code == 143 and info.value.__cause__ is None
