"""Env transforms of Retrieve-then-Steer: the success-memory writer."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, fields, replace

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.envs import EnvBase
from torchrl.envs.transforms import Transform

from rts_torchrl.envs.episodes import _reset_envs
from rts_torchrl.keys import KEY_KEY, rename_keys
from rts_torchrl.memory import CommitResult, SuccessMemory

__all__ = ["SuccessMemoryWriter"]


class SuccessMemoryWriter(Transform):
    """Writes the successful prefixes of finished episodes into a :class:`SuccessMemory`.

    At every decision step the transform records, per environment of the batch, the
    retrieval key the policy used, the progress signal observed then and the control actions
    the environment executed, in the memory's episode buffer
    (:meth:`SuccessMemory.record_decision` / :meth:`~SuccessMemory.record_action`; the memory
    keeps a frame only at the evaluation times of its interval :math:`\\Delta`). The writer
    itself holds no per-episode state. When an environment reports done, the episode is
    calibrated by the memory's progress estimator and the accepted prefix (decisions up to the
    progress peak of an episode with :math:`P \\ge \\eta`) is committed. An episode cut by a
    reset before done is discarded.

    The done and reset entries are the parent environment's (its root ``done`` key and its
    ``reset_keys``, as TorchRL's :class:`~torchrl.envs.InitTracker` reads them), unless they
    were renamed with :meth:`set_keys`.

    Two ways of executing chunks are supported:

    * the environment steps a slice of the chunk per TorchRL step (``action`` of shape
      ``[*B, n, A]``, e.g. :class:`~rts_torchrl.envs.AlohaBimanualEnv` with
      ``actions_per_step=n`` or TorchRL's :class:`~torchrl.envs.MultiAction`): every step is
      a decision and the key is read from the input tensordict at ``("rts", "key")``. The
      env's ``executed_actions`` entry, when present, says how many of the ``n`` actions ran
      before the episode ended;
    * :class:`~torchrl.modules.MultiStepActorWrapper` executing one action per step: the
      wrapper does not pass the RtS entries on, so decision steps are read from its
      ``counter`` (``1`` right after a re-plan) and the key is recomputed with ``key_fn``
      (e.g. :meth:`RetrieveThenSteerPolicy.retrieval_key`).

    Place the transform on the batched environment (``TransformedEnv(SerialEnv(...),
    writer)`` or around a :class:`~torchrl.envs.ParallelEnv`) so that the memory lives in
    the process that runs the policy.

    Args:
        memory (SuccessMemory): the memory to write to; it needs at least as many episode
            buffers (``num_envs``) as the batch has environments.

    Keyword Args:
        signal_key (NestedKey, optional): the progress signal the memory's estimator reads:
            the stage for :class:`~rts_torchrl.memory.EnvStageProgress`, a camera frame for a
            learned critic. Defaults to ``None``: the estimator's own ``signal_key``.
        task (str or int, optional): task of the committed entries. Defaults to ``-1``.
        key_fn (callable, optional): ``td -> key [*B, D]``, used when the input carries no key
            (chunks executed by ``MultiStepActorWrapper``). Defaults to ``None``.
        on_commit (callable, optional): called as ``on_commit(env_index, result)`` with the
            :class:`~rts_torchrl.memory.CommitResult` of each finished episode. Defaults to
            ``None``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.envs import TransformedEnv
        >>> from torchrl.testing.mocking_classes import ContinuousActionVecMockEnv
        >>> from rts_torchrl.memory import EnvStageProgress, SuccessMemory
        >>> memory = SuccessMemory(key_dim=4, horizon=2, action_dim=7,
        ...                        estimator=EnvStageProgress(1, signal_key="done"))
        >>> writer = SuccessMemoryWriter(memory)
        >>> writer.signal_key
        'done'
        >>> env = TransformedEnv(ContinuousActionVecMockEnv(), writer)
        >>> td = env.reset()
        >>> for _ in range(3):
        ...     td["rts", "key"] = torch.randn(4)
        ...     td["action"] = torch.randn(7)
        ...     td = env.step(td)["next"]
        >>> writer.num_decisions(0)
        3
    """

    @dataclass
    class _AcceptedKeys:
        """Keys read by :class:`SuccessMemoryWriter`.

        Attributes:
            key: retrieval key of a decision. Defaults to ``("rts", "key")``.
            action: executed action(s). Defaults to ``"action"``.
            done: end of episode. Defaults to the parent env's root done key (``"done"``
                without a parent).
            executed: number of control actions executed by a step. Defaults to
                ``"executed_actions"`` (optional entry).
            counter: ``MultiStepActorWrapper``'s action counter. Defaults to ``"counter"``.
            reset: partial-reset mask. Defaults to the parent env's first reset key
                (``"_reset"`` without a parent).
        """

        key: NestedKey = KEY_KEY
        action: NestedKey = "action"
        done: NestedKey = "done"
        executed: NestedKey = "executed_actions"
        counter: NestedKey = "counter"
        reset: NestedKey = "_reset"

    def __init__(
        self,
        memory: SuccessMemory,
        *,
        signal_key: NestedKey | None = None,
        task: str | int = -1,
        key_fn: Callable[[TensorDictBase], torch.Tensor] | None = None,
        on_commit: Callable[[int, CommitResult], None] | None = None,
    ) -> None:
        if not isinstance(memory, SuccessMemory):
            raise TypeError(
                f"SuccessMemoryWriter: memory must be a SuccessMemory, got {type(memory).__name__}."
            )
        if signal_key is None:
            signal_key = getattr(memory.estimator, "signal_key", None)
            if signal_key is None:
                raise TypeError(
                    f"SuccessMemoryWriter: the memory's estimator {type(memory.estimator).__name__} "
                    "declares no signal_key; pass signal_key= (the entry it reads) to the writer "
                    "or give the estimator a signal_key attribute."
                )
        super().__init__(in_keys=[], out_keys=[])
        self.memory = memory
        self.signal_key = signal_key
        self.task = task
        self.key_fn = key_fn
        self.on_commit = on_commit
        self._tensor_keys = self._AcceptedKeys()
        self._renamed: set[str] = set()
        self._env_keys_read = False  # done/reset keys taken from the current parent

    @property
    def tensor_keys(self) -> SuccessMemoryWriter._AcceptedKeys:
        """The keys the writer reads; done/reset follow the parent env unless renamed."""
        self._read_env_keys()
        return self._tensor_keys

    def set_keys(self, **kwargs) -> SuccessMemoryWriter:
        """Renames the keys the writer reads, e.g. ``set_keys(key=("my", "key"))``.

        A renamed ``done`` or ``reset`` key is used as given, whatever the parent env declares.
        """
        rename_keys(self, kwargs)
        self._renamed.update(kwargs)
        return self

    def set_container(self, container) -> None:
        super().set_container(container)
        self._env_keys_read = False

    def reset_parent(self) -> None:
        super().reset_parent()
        self._env_keys_read = False

    def clone(self) -> SuccessMemoryWriter:
        """A writer of the same memory with its own keys and no parent."""
        other = super().clone()
        other._tensor_keys = replace(self._tensor_keys)
        other._renamed = set(self._renamed)
        other._env_keys_read = False
        return other

    def _read_env_keys(self) -> None:
        """Takes the done and reset keys from the parent env (once per parent)."""
        if self._env_keys_read:
            return
        parent = self.parent if "_container" in self.__dict__ else None
        if parent is None:
            return
        defaults = {f.name: f.default for f in fields(self._AcceptedKeys)}
        done, reset = self._parent_done_reset(parent)
        for name, value in (("done", done), ("reset", reset)):
            if name not in self._renamed:
                setattr(self._tensor_keys, name, defaults[name] if value is None else value)
        self._env_keys_read = True

    @staticmethod
    def _parent_done_reset(parent: EnvBase) -> tuple[NestedKey | None, NestedKey | None]:
        """``(done key, reset key)`` of ``parent``'s shallowest done group."""
        reset_keys = list(parent.reset_keys)
        if not reset_keys:
            return None, None
        reset = reset_keys[0]  # sorted by depth: the root group first
        root = () if isinstance(reset, str) else tuple(reset[:-1])

        def leaf(key):
            return key if isinstance(key, str) else key[-1]

        group = [k for k in parent.done_keys if (() if isinstance(k, str) else tuple(k[:-1])) == root]
        named = [k for k in group if leaf(k) == "done"]
        others = [k for k in group if leaf(k) not in ("terminated", "truncated")]
        if named:
            return named[0], reset
        if len(others) == 1:
            return others[0], reset
        raise ValueError(
            f"SuccessMemoryWriter: cannot tell the end-of-episode key among the parent env's "
            f"done keys {parent.done_keys}; pass it with writer.set_keys(done=...)."
        )

    def num_decisions(self, env_index: int) -> int:
        """Decisions buffered for the running episode of ``env_index``."""
        return self.memory.buffers[env_index].num_decisions

    # ----------------------------------------------------------------- helpers
    @staticmethod
    def _flat(td: TensorDictBase) -> TensorDictBase:
        if td.batch_dims == 0:
            return td.unsqueeze(0)
        return td.reshape(-1) if td.batch_dims > 1 else td

    def _check_batch(self, n: int) -> None:
        if n > len(self.memory.buffers):
            raise ValueError(
                f"SuccessMemoryWriter: the environment batch has {n} environments but the "
                f"memory holds {len(self.memory.buffers)} episode buffers; build the memory "
                f"with SuccessMemory(..., num_envs={n})."
            )

    def _decision_keys(self, td: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor] | None:
        """``(mask [N] of decision envs, keys [n_decisions, D])``, or ``None``."""
        keys = td.get(self.tensor_keys.key, None)
        counter = td.get(self.tensor_keys.counter, None)
        if counter is None:
            if keys is None:
                raise KeyError(
                    f"SuccessMemoryWriter: the step input holds no retrieval key at "
                    f"{self.tensor_keys.key} and no MultiStepActorWrapper counter at "
                    f"{self.tensor_keys.counter}; run a RetrieveThenSteerPolicy (or pass key_fn)."
                )
            return torch.ones(td.shape[0], dtype=torch.bool), keys
        mask = counter.reshape(td.shape[0]) == 1
        if not mask.any():
            return mask, None
        if self.key_fn is not None:
            return mask, self.key_fn(td[mask])
        if keys is None:
            raise ValueError(
                "SuccessMemoryWriter: chunks are executed by MultiStepActorWrapper, which does "
                "not pass the retrieval key on; pass key_fn=rts_policy.retrieval_key."
            )
        return mask, keys[mask]

    # ------------------------------------------------------------ transform API
    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        td, nxt = self._flat(tensordict), self._flat(next_tensordict)
        n = td.shape[0]
        self._check_batch(n)
        keys_in = self.tensor_keys
        decisions = self._decision_keys(td)
        actions = td.get(keys_in.action)
        done = self._get(nxt, keys_in.done, "done").reshape(n)
        executed = nxt.get(keys_in.executed, None)
        signal = self._get(td, self.signal_key, "signal")
        mask, keys = decisions
        final = self._get(nxt, self.signal_key, "signal") if done.any() else None
        # plan the whole batch, validate every env's values, then record: a bad value of any
        # env raises before anything of this step is buffered for any env
        plan = []
        rows = iter(keys) if keys is not None else iter(())
        for b in range(n):
            key = next(rows) if mask[b] else None
            if key is None and not self.memory.buffers[b].num_decisions:
                continue  # the writer joined mid-episode: wait for the next episode
            act = actions[b]
            if act.ndim == 1:
                act = act.unsqueeze(0)
            count = act.shape[0] if executed is None else int(executed[b].reshape(-1)[0])
            plan.append((b, key, signal[b] if key is not None else None, act[:count],
                         final[b] if done[b] else None))
        for b, key, sig, act, fin in plan:
            try:
                self.memory.validate(b, key=key, actions=act, signal=sig, final_signal=fin)
            except (ValueError, TypeError) as err:
                raise type(err)(
                    f"{err} (SuccessMemoryWriter: env {b} of the batched step; nothing of this "
                    "step was recorded for any env)"
                ) from None
        for b, key, sig, act, fin in plan:
            if key is not None:
                self.memory.record_decision(key, b, signal=sig)
            for a in act:
                self.memory.record_action(a, b)
            if fin is not None:
                self._finish(b, fin)
        return next_tensordict

    def _get(self, td: TensorDictBase, key: NestedKey, what: str):
        value = td.get(key, None)
        if value is None:
            raise KeyError(
                f"SuccessMemoryWriter: the env's step output holds no {what} entry {key!r} "
                f"(it has {sorted(map(str, td.keys(True, True)))}); rename it with "
                + ("signal_key=." if what == "signal" else f"writer.set_keys({what}=...).")
            )
        return value

    def _finish(self, env_index: int, final_signal) -> None:
        if self.memory.buffers[env_index].actions:
            result = self.memory.commit(env_index, final_signal=final_signal, task=self.task)
            if self.on_commit is not None:
                self.on_commit(env_index, result)
        else:
            self.memory.discard(env_index)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        n = len(self.memory.buffers)
        for b in _reset_envs(self, tensordict, n):
            if b < n and self.memory.buffers[b].num_decisions:
                self.memory.discard(b)
        return tensordict_reset

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(memory={self.memory!r}, signal_key={self.signal_key!r}, "
            f"task={self.task!r})"
        )
