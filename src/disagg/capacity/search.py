"""The largest count that fits, by trying: double while it fits, then bisect down to a relative precision."""

from __future__ import annotations

from collections.abc import Callable


def largest_that_fits(fits: Callable[[int], bool], start: int = 1, precision: float = 0.05,
                      limit: int = 2 ** 24) -> tuple[int, int | None, list[tuple[int, bool]]]:
  """(largest n tried that fit, 0 if none; smallest n tried that failed, None if `limit` fit; the tries in
  order). The two bracket the true largest within `precision` of it, or 1 apart."""
  if start < 1:
    raise ValueError(f"start {start}: must be >= 1")
  if not 0 < precision < 1:
    raise ValueError(f"precision {precision}: must lie in (0, 1)")
  tries: list[tuple[int, bool]] = []

  def attempt(n: int) -> bool:
    ok = fits(n)
    tries.append((n, ok))
    return ok

  low, high, n = 0, None, start
  while n <= limit:
    if not attempt(n):
      high = n
      break
    low, n = n, n * 2
  if high is None:
    return low, None, tries
  while high - low > max(1, precision * low):
    middle = (low + high) // 2
    if attempt(middle):
      low = middle
    else:
      high = middle
  return low, high, tries
