"""How a training run stops early: a peer that fails, or a signal (Ctrl-C, or SIGTERM from torchrun or a
batch scheduler). Either way the learner writes its checkpoint first, and nothing interrupts that write."""

from __future__ import annotations

import signal
import threading
from contextlib import contextmanager

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)
"""Signals that checkpoint and stop a run."""


class PeerFault(RuntimeError):
  """Another learner failed or did not answer within the timeout; the message names it."""


class Interrupted(KeyboardInterrupt):
  """A stop signal arrived; the process exits with 128 + the signal's number, as a shell reports it."""

  def __init__(self, signum: int) -> None:
    super().__init__(signal.Signals(signum).name)
    self.signum = signum

  @property
  def exit_code(self) -> int:
    return 128 + self.signum


class StopSignals:
  """While active, the first SIGINT or SIGTERM raises `Interrupted` in the main thread; later ones, and
  any that arrive while `held()`, are only recorded (a second Ctrl-C, or torchrun's SIGTERM after the
  terminal's SIGINT, must not abort the checkpoint being written)."""

  def __init__(self) -> None:
    self.received: int | None = None
    self._holding = False
    self._raised = False
    self._previous: dict[int, object] = {}

  def _handle(self, signum: int, frame) -> None:
    self.received = self.received or signum
    if not (self._holding or self._raised):
      self._raised = True
      raise Interrupted(signum)

  @contextmanager
  def held(self, raise_after: bool = True):
    """Signals wait until the block ends; one that came meanwhile is raised then if `raise_after` (a run
    that is stopping anyway passes False)."""
    self._holding = True
    try:
      yield
    finally:
      self._holding = False
    if raise_after and self.received is not None and not self._raised:
      self._raised = True
      raise Interrupted(self.received)

  def install(self) -> StopSignals:
    # Python runs signal handlers in the main thread only; elsewhere the default behaviour stays.
    if threading.current_thread() is threading.main_thread():
      self._previous = {s: signal.signal(s, self._handle) for s in STOP_SIGNALS}
    return self

  def restore(self) -> None:
    """The handlers from before `install`."""
    for s, handler in self._previous.items():
      signal.signal(s, handler)
    self._previous = {}
