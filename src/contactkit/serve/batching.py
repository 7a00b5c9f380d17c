"""Dynamic micro-batching of predict requests inside the service's event loop.

Several robots (or several controllers on one robot) asking the same model at
once is the normal load of the service. One request of the contact-dynamics
rollout costs about 1 ms of model time on one core, most of it per-call
overhead that does not grow with the batch, so requests that arrive together
are run as one batch and answered separately:

- A request joins the queue of its (model, module, input signature); the
  signature is the set of inputs with their dtypes and every dimension but
  the first, so only requests that concatenate along the batch axis share a
  batch.
- The queue is flushed on the event loop's next turns, once every predict
  request that has already started (body being read, inputs being validated)
  has joined or a few turns have passed, so no request waits on a slow
  client: batching only gathers what is already there, it never sleeps.
- Results are split back along the batch axis. If a batched call raises,
  each request of the batch is run alone, so an error stays with the request
  that caused it.

Only predictors that declare ``batchable = True`` (every input and output has
the batch axis first and samples do not interact) are batched; the rest run
one request at a time, as before.
"""

from __future__ import annotations

import asyncio
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

MAX_BATCH = 64
"""Most samples in one batched call (along the batch axis)."""
MAX_TURNS = 4
"""Most event-loop turns a flush waits for requests that have started but not yet joined."""


@dataclass
class _Queue:
    predictor: Any
    module: str
    items: list[tuple[dict[str, np.ndarray], asyncio.Future]] = field(default_factory=list)


def _batch_size(inputs: Mapping[str, np.ndarray]) -> int:
    """Samples in one request (every input shares the first axis)."""
    return len(next(iter(inputs.values())))


def _signature(inputs: Mapping[str, np.ndarray]) -> tuple:
    return tuple(sorted((k, v.dtype.str, v.shape[1:]) for k, v in inputs.items()))


class Ticket:
    """One predict request between :meth:`MicroBatcher.started` and joining a batch (or leaving)."""

    __slots__ = ("left",)

    def __init__(self) -> None:
        self.left = False


class MicroBatcher:
    """Gathers concurrent predict calls per (predictor, module, signature) into one call.

    ``ticket = started()`` when a predict request begins (before its body is
    read), ``await run(..., ticket)`` for the outputs, and ``leave(ticket)``
    when the request ends (a no-op once it has joined a batch), so a request
    that fails before joining does not hold up the next flush.
    """

    def __init__(self, max_batch: int = MAX_BATCH, max_turns: int = MAX_TURNS):
        self.max_batch, self.max_turns = max_batch, max_turns
        self._queues: dict[tuple, _Queue] = {}
        self._starting = 0  # tickets handed out that have neither joined a queue nor left
        self._flush_scheduled = False
        self.calls = 0  # batched model calls made (for tests and the benchmark)
        self.samples = 0  # requests answered through them

    def started(self) -> "Ticket":
        self._starting += 1
        return Ticket()

    def leave(self, ticket: "Ticket") -> None:
        if not ticket.left:
            ticket.left = True
            self._starting -= 1

    async def run(self, predictor: Any, module: str, inputs: dict[str, np.ndarray],
                  ticket: "Ticket | None" = None) -> dict[str, np.ndarray]:
        if ticket is not None:
            self.leave(ticket)  # it has joined: no longer "starting"
        if not getattr(predictor, "batchable", False):
            return predictor.run(module, inputs)
        loop = asyncio.get_running_loop()
        fut = loop.create_future()
        key = (id(predictor), module, _signature(inputs))
        queue = self._queues.get(key)
        if queue is None:
            queue = self._queues[key] = _Queue(predictor, module)
        queue.items.append((inputs, fut))
        if not self._flush_scheduled:
            self._flush_scheduled = True
            loop.call_soon(self._flush, 0)
        return await fut

    def _flush(self, turn: int) -> None:
        loop = asyncio.get_running_loop()
        if self._starting > 0 and turn < self.max_turns:
            loop.call_soon(self._flush, turn + 1)  # let started requests join this batch
            return
        self._flush_scheduled = False
        queues, self._queues = self._queues, {}
        for queue in queues.values():
            chunk, n = [], 0
            for item in queue.items:  # consecutive chunks of at most max_batch samples (a larger request alone)
                size = _batch_size(item[0])
                if chunk and n + size > self.max_batch:
                    self._run_chunk(queue.predictor, queue.module, chunk)
                    chunk, n = [], 0
                chunk.append(item)
                n += size
            if chunk:
                self._run_chunk(queue.predictor, queue.module, chunk)

    def _run_chunk(self, predictor: Any, module: str, chunk: list) -> None:
        live = [(i, f) for i, f in chunk if not f.done()]  # a client that went away leaves a cancelled future
        if not live:
            return
        if len(live) > 1:
            sizes = [_batch_size(i) for i, _ in live]
            names = live[0][0].keys()
            try:
                out = predictor.run(module, {k: np.concatenate([i[k] for i, _ in live]) for k in names})
                bounds = np.cumsum(sizes)[:-1]
                parts = {k: np.split(np.asarray(v), bounds) for k, v in out.items()}
                self.calls += 1
                self.samples += len(live)
                for j, (_, fut) in enumerate(live):
                    fut.set_result({k: p[j] for k, p in parts.items()})
                return
            except Exception:  # noqa: BLE001 - run each alone so the error reaches only its own request
                pass
        for inputs, fut in live:
            try:
                result = predictor.run(module, inputs)
            except Exception as exc:  # noqa: BLE001 - handed to the request's own handler
                fut.set_exception(exc)
            else:
                self.calls += 1
                self.samples += 1
                fut.set_result(result)
