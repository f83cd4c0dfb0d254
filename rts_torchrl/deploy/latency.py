"""Comparable decision latency: the base and the RtS path timed on the same replayed decisions.

The arms of ``rts deploy`` run one after the other, so their in-episode latencies (each
record's ``latency_s``) are taken under whatever else the machine did at the time: a test
suite or a compile beside one arm moves their ratio by tens of percent. Here both paths are
timed in one process, on the same inputs, call by call:

1. :class:`DecisionSample`, a forward pre-hook on the RtS arm's actor, keeps a uniform sample
   (reservoir sampling) of the inputs the actor decided on during the deployment: the
   observation entries the policy reads, the decision's noise and the guard's ``steer``
   switch, copied before the actor's own latency timer starts;
2. after the last episode, :func:`compare_latency` replays those inputs through the frozen
   base sampler and through the RtS policy with its final memory and calibrated gates,
   interleaved call by call (:func:`time_decisions`), and reports the median of the paired
   per-decision ratios RtS / base.

``benchmarks/bench_deploy_overhead.py`` times its paths with the same
:func:`time_decisions`.
"""

from __future__ import annotations

import random
import statistics
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey

__all__ = ["DecisionSample", "DecisionTimings", "time_decisions", "compare_latency",
           "measure_arm_latency"]


class DecisionSample:
    """A uniform sample of the inputs an actor decides on, kept for a replay.

    Reservoir sampling (Vitter's algorithm R): after ``n`` calls every one of them is in
    :attr:`inputs` with probability ``min(1, size / n)``, whatever ``n`` turns out to be, and
    a call is copied only when it is kept. :meth:`attach` registers the sample as a forward
    pre-hook of a module (PyTorch's ``register_forward_pre_hook``), so the copy is made before
    the module runs: a :class:`~rts_torchrl.modules.ChunkExecutionActor`'s latency timer does
    not see it.

    Args:
        size (int): inputs kept, ``>= 0`` (``0`` keeps none).
        keys (sequence of NestedKey): the entries of each input kept; entries an input does
            not have are skipped (e.g. the guard's ``steer`` switch without a guard).

    Keyword Args:
        seed (int, optional): seed of the choice of the kept calls. Defaults to ``0``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> double = TensorDictModule(lambda x: 2 * x, in_keys=["x"], out_keys=["y"])
        >>> sample = DecisionSample(3, keys=["x"], seed=0)
        >>> handle = sample.attach(double)
        >>> for i in range(10):
        ...     _ = double(TensorDict(x=torch.tensor(float(i))))
        >>> handle.remove()
        >>> sample.seen, len(sample.inputs), sorted(sample.inputs[0].keys())
        (10, 3, ['x'])
    """

    def __init__(self, size: int, keys: Sequence[NestedKey], *, seed: int = 0) -> None:
        if isinstance(size, bool) or not isinstance(size, int) or size < 0:
            raise ValueError(f"DecisionSample: size must be an integer >= 0, got {size!r}.")
        keys = list(keys)
        if not keys:
            raise ValueError("DecisionSample: keys must name at least one entry of the inputs "
                             "(e.g. the policy's in_keys).")
        self.size = size
        self.keys = keys
        self.seen = 0
        self.inputs: list[TensorDictBase] = []
        self._rng = random.Random(int(seed))

    def attach(self, module: torch.nn.Module):
        """Registers the sample as a forward pre-hook of ``module``; returns the hook's handle
        (``handle.remove()`` detaches it)."""
        return module.register_forward_pre_hook(self._hook, with_kwargs=True)

    def _hook(self, module, args, kwargs) -> None:
        td = args[0] if args else kwargs.get("tensordict")
        if isinstance(td, TensorDictBase):
            self.add(td)

    def add(self, tensordict: TensorDictBase) -> None:
        """Offers one input to the sample (copied if kept)."""
        self.seen += 1
        if len(self.inputs) < self.size:
            self.inputs.append(self._copy(tensordict))
            return
        j = self._rng.randrange(self.seen)
        if j < self.size:
            self.inputs[j] = self._copy(tensordict)

    def _copy(self, tensordict: TensorDictBase) -> TensorDictBase:
        return tensordict.select(*self.keys, strict=False).clone()


@dataclass
class DecisionTimings:
    """What :func:`time_decisions` measured.

    Attributes:
        seconds: path -> one list per input of its timed calls' wall-clock seconds.
        outputs: path -> its output on each input (of the first timed call).
        calls: path -> timed calls made (``len(inputs) * repeats`` each).
    """

    seconds: dict[str, list[list[float]]]
    outputs: dict[str, list[TensorDictBase]]
    calls: dict[str, int]

    def per_decision(self, path: str) -> list[float]:
        """The median seconds of ``path`` on each input."""
        return [statistics.median(t) for t in self.seconds[path]]


def time_decisions(
    paths: Mapping[str, Callable[[TensorDictBase], TensorDictBase]],
    inputs: Sequence[TensorDictBase],
    *,
    repeats: int = 3,
    warmup: int = 1,
) -> DecisionTimings:
    """Times every path on every input, interleaved call by call.

    For repeat ``r`` and input ``i``, every path is called once on its own copy of input
    ``i`` (copied before its timer starts), in the order of ``paths`` rotated by ``i + r``:
    with two paths the order alternates call by call, so neither path always runs first
    after the other's work, and load from other processes falls on every path alike. Each
    call is timed alone with :func:`time.perf_counter`. Before that every path is called
    ``warmup`` times untimed on the first input.

    Args:
        paths (mapping): name -> a TensorDict module (e.g. a
            :class:`~rts_torchrl.modules.RetrieveThenSteerPolicy`).
        inputs (sequence of TensorDictBase): the decisions replayed; none is modified.

    Keyword Args:
        repeats (int, optional): timed calls per input and path. Defaults to ``3``.
        warmup (int, optional): untimed calls per path first. Defaults to ``1``.

    Returns:
        DecisionTimings: the seconds of every call, the outputs and the call counts.

    Raises:
        ValueError: no path, no input, ``repeats < 1`` or ``warmup < 0``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> paths = {"a": TensorDictModule(torch.sin, in_keys=["x"], out_keys=["y"]),
        ...          "b": TensorDictModule(torch.cos, in_keys=["x"], out_keys=["y"])}
        >>> inputs = [TensorDict(x=torch.randn(3)) for _ in range(4)]
        >>> t = time_decisions(paths, inputs, repeats=2)
        >>> t.calls, len(t.per_decision("a")), "y" in inputs[0].keys()
        ({'a': 8, 'b': 8}, 4, False)
    """
    names = list(paths)
    if not names:
        raise ValueError("time_decisions: pass at least one path to time.")
    if not inputs:
        raise ValueError("time_decisions: no inputs to replay.")
    if isinstance(repeats, bool) or not isinstance(repeats, int) or repeats < 1:
        raise ValueError(f"time_decisions: repeats must be an integer >= 1, got {repeats!r}.")
    if isinstance(warmup, bool) or not isinstance(warmup, int) or warmup < 0:
        raise ValueError(f"time_decisions: warmup must be an integer >= 0, got {warmup!r}.")
    for name in names:
        for _ in range(warmup):
            paths[name](inputs[0].clone())
    seconds = {name: [[] for _ in inputs] for name in names}
    outputs: dict[str, list[TensorDictBase]] = {name: [] for name in names}
    with torch.no_grad():
        for r in range(repeats):
            for i, td in enumerate(inputs):
                shift = (i + r) % len(names)
                for name in names[shift:] + names[:shift]:
                    copy = td.clone()
                    start = time.perf_counter()
                    out = paths[name](copy)
                    seconds[name][i].append(time.perf_counter() - start)
                    if r == 0:
                        outputs[name].append(out)
    return DecisionTimings(seconds, outputs, {n: len(inputs) * repeats for n in names})


def _quartiles(values: Sequence[float]) -> list[float]:
    if len(values) < 2:
        return [values[0], values[0]]
    q1, _, q3 = statistics.quantiles(values, n=4, method="inclusive")
    return [q1, q3]


def compare_latency(base, rts, inputs: Sequence[TensorDictBase], *, repeats: int = 3,
                    warmup: int = 1, source: str = "the given decisions") -> dict[str, Any]:
    """The comparable decision latency of ``rts`` against ``base``, as one JSON-ready block.

    Both are timed on the same ``inputs`` with :func:`time_decisions`. Per input, each path's
    time is the median of its ``repeats`` calls; the headline ``paired_ratio`` is the median
    over inputs of RtS / base on the same input (pairs share the observation, the noise and
    the machine's load of the moment), ``ratio_of_medians`` the ratio of the paths' median
    times.

    Args:
        base: the frozen base sampler's policy.
        rts: the steered policy (a :class:`~rts_torchrl.modules.RetrieveThenSteerPolicy`:
            its ``has_prior`` and ``t0`` outputs are counted).
        inputs (sequence of TensorDictBase): the decisions replayed.

    Keyword Args:
        repeats (int, optional): timed calls per input and path. Defaults to ``3``.
        warmup (int, optional): untimed calls per path first. Defaults to ``1``.
        source (str, optional): what the inputs are, for the ``method`` string.

    Returns:
        dict: ``method`` (how it was measured, in words), ``decisions``, ``repeats``,
        ``torch_threads``, ``calls`` (timed calls per path), ``base_ms`` / ``rts_ms`` (median
        per-decision times), ``paired_ratio`` with ``paired_ratio_quartiles``,
        ``ratio_of_medians``, ``replayed_with_prior`` / ``replayed_mean_t0`` (what RtS did on
        the replayed decisions) and ``per_decision_ms``.
    """
    timings = time_decisions({"base": base, "rts": rts}, inputs, repeats=repeats, warmup=warmup)
    b, s = timings.per_decision("base"), timings.per_decision("rts")
    ratios = [si / bi for si, bi in zip(s, b)]
    keys = getattr(rts, "tensor_keys", None)
    with_prior = mean_t0 = None
    if keys is not None:
        outs = timings.outputs["rts"]
        priors = [out.get(keys.has_prior, None) for out in outs]
        t0s = [out.get(keys.t0, None) for out in outs]
        if all(p is not None for p in priors):
            with_prior = float(torch.cat([p.reshape(-1).double() for p in priors]).mean())
        if all(t is not None for t in t0s):
            mean_t0 = float(torch.cat([t.reshape(-1).double() for t in t0s]).mean())
    threads = torch.get_num_threads()
    n = len(inputs)
    method = (f"replayed {n} of {source}; both paths interleaved call by call in one process "
              f"(order alternating), each timed alone with time.perf_counter, {repeats} timed "
              f"call{'s' if repeats != 1 else ''} per decision and path after {warmup} untimed; "
              f"ratio = median over decisions of RtS / base; torch threads {threads}")
    return {
        "method": method,
        "decisions": n,
        "repeats": repeats,
        "torch_threads": threads,
        "calls": dict(timings.calls),
        "base_ms": 1e3 * statistics.median(b),
        "rts_ms": 1e3 * statistics.median(s),
        "paired_ratio": statistics.median(ratios),
        "paired_ratio_quartiles": _quartiles(ratios),
        "ratio_of_medians": statistics.median(s) / statistics.median(b),
        "replayed_with_prior": with_prior,
        "replayed_mean_t0": mean_t0,
        "per_decision_ms": {"base": [1e3 * t for t in b], "rts": [1e3 * t for t in s]},
    }


def measure_arm_latency(cfg, frozen, policy, sample: DecisionSample, *,
                        rename: Mapping[str, NestedKey] | None = None) -> dict[str, Any] | None:
    """:func:`compare_latency` of an RtS arm that just ran: its ``policy`` (final memory and
    gates) against the frozen base sampler of ``cfg`` (built here, with the same key
    ``rename``), on the decisions ``sample`` kept; ``None`` when it kept none.

    The block gets ``sampled_from`` (decisions the arm took), ``requested``
    (``cfg.latency.decisions``), ``memory_entries`` and ``wall_s`` (what the replay cost).
    """
    from rts_torchrl.deploy.build import key_dim_of, make_policy
    from rts_torchrl.memory import SuccessMemory
    from rts_torchrl.modules.actor import ChunkExecutionActor

    if not sample.inputs:
        return None
    empty = SuccessMemory(key_dim_of(frozen, cfg.memory.key_dim), frozen.chunk_size,
                          frozen.action_dim)
    try:
        base = ChunkExecutionActor(make_policy(cfg, frozen, empty, "base"), cfg.execute)
        if rename:
            base.set_keys(**rename)  # the replayed inputs carry the renamed keys
        entries = len(policy.memory)
        n = len(sample.inputs)
        which = "all" if n == sample.seen else "a uniform sample"
        source = (f"the RtS arm's {sample.seen} decisions ({which}: their observations, noise "
                  f"and guard switch) with the arm's final memory ({entries} entries) and "
                  "calibrated gates, against the frozen base sampler")
        start = time.perf_counter()
        block = compare_latency(base.policy, policy, sample.inputs, repeats=cfg.latency.repeats,
                                source=source)
    finally:
        empty.close()
    block.update(sampled_from=sample.seen, requested=cfg.latency.decisions,
                 memory_entries=entries, wall_s=time.perf_counter() - start)
    return block
