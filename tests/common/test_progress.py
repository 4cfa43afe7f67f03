"""The progress helper's handling of Ctrl-C."""

import signal

import pytest

from stages.common import progress


@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")
def test_a_ctrl_c_swallowed_by_a_finaliser_is_honoured_at_the_next_progress_step():
    """Python drops a KeyboardInterrupt raised while a finaliser runs; the next step of a progress loop raises it
    again, and closes the loop's source (a generator's cleanup, such as a worker pool's, runs at once)."""
    closed = []

    def frames():
        try:
            yield from range(10)
        finally:
            closed.append(True)

    class Finalised:
        def __del__(self):
            progress.interrupt(signal.SIGINT, None)

    seen = []
    try:
        with pytest.raises(KeyboardInterrupt):
            for k in progress.track(frames(), "frames", total=10):
                seen.append(k)
                if k == 3:
                    Finalised()  # freed at once: the handler's KeyboardInterrupt is dropped inside __del__
        assert seen == [0, 1, 2, 3] and closed == [True]
    finally:
        progress.clear_interrupt()
    assert list(progress.track(range(3), "after")) == [0, 1, 2]
