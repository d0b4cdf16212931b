"""Chunked execution with horizon E and delay d on a simulator's clock.

This is flashvla's `Controller::step` (runtime/control/mod.rs), FlashVLA's async manager
semantics, with the wall clock replaced by the simulator's: one `act` is one control period.

- A chunk is executed for E steps. After E - d of them the next inference is launched with that
  step's observation; its chunk replaces the current one at the boundary, d steps later. The
  simulator never waits for it: this is an inference that takes exactly d control periods, the
  budget a robot gives it. d = 0 is synchronous: launch at the boundary, use the result at once.
- The first step of an episode has nothing running: it launches and uses the result at once, as
  the controller does.
- A cold-start reply (a streaming policy's first N - 1 inferences) is a hold chunk, executed for
  E steps like any chunk.
- `skip_stale` consumes rows [d, d + E) of a promoted chunk (off by default, as in the controller).
- `rtc` (the controller's `rtc`, LeRobot's action queue with RTC): each launch also hands the
  inference the executing chunk's rows not yet executed (the leftover) with the delay d, as
  `infer(obs, rtc=(leftover, d))`; the new chunk is consumed over rows [d, d + E), as LeRobot's
  queue drops the rows its inference delay covered. A chunk the loop waited for (the episode's
  first, every one at d = 0) had no delay and runs from row 0. The episode's first inference
  has no leftover (`rtc=None`).

`infer(obs)` returns (rows [R, A], hold: bool); the scheduler only calls it and never looks inside
the observation, so the same schedule drives flashvla through its server and LeRobot in PyTorch.
"""


class Scheduler:
    def __init__(self, horizon, delay, infer, skip_stale=False, rtc=False):
        if horizon < 1:
            raise ValueError("horizon E must be at least 1")
        if not 0 <= delay <= horizon:
            raise ValueError(f"delay d = {delay} must satisfy 0 <= d <= E = {horizon}")
        self.e, self.d, self.infer, self.skip_stale, self.rtc = horizon, delay, infer, skip_stale, rtc
        self.current = None  # (rows, hold) being executed
        self.executed = 0
        self.in_flight = None  # the launched inference's result, usable at the next boundary
        self.inferences = 0
        self.hold_chunks = 0
        self.log = []  # per step: (launched here?, index of the inference whose row executes)

    def _offset(self, waited):
        """The first row executed of a promoted chunk."""
        if self.skip_stale:
            return self.d
        return 0 if (waited or not self.rtc) else self.d

    def _launch(self, obs):
        self.inferences += 1
        if self.rtc:
            left = None
            if self.current is not None and not self.current[1]:
                left = self.current[0][self.current[3] + self.executed:]
            rows, hold = self.infer(obs, rtc=None if left is None else (left, self.d))
        else:
            rows, hold = self.infer(obs)
        self.in_flight = (rows, hold, self.inferences - 1)

    def act(self, obs_fn):
        """The action for this control period. `obs_fn()` renders the observation; it is called
        only on steps that launch an inference (a simulator skips rendering on the others)."""
        launched = False
        if self.current is None or self.executed >= self.e:
            if self.in_flight is None:  # nothing running: launch now and wait
                self._launch(obs_fn())
                launched = True
            rows, hold, index = self.in_flight
            self.in_flight = None
            offset = self._offset(waited=launched)
            if len(rows) < self.e + offset:
                raise ValueError(f"a chunk of {len(rows)} rows cannot serve E = {self.e}"
                                 + (f" after skipping d = {self.d}" if offset else ""))
            self.current = (rows, hold, index, offset)
            self.hold_chunks += hold
            self.executed = 0
        if self.d > 0 and self.executed == self.e - self.d and self.in_flight is None:
            self._launch(obs_fn())
            launched = True
        rows, hold, index, offset = self.current
        action = rows[offset + self.executed]
        self.executed += 1
        self.log.append((launched, index))
        return action, hold
