"""Starting an episode in the middle of a task: banks of world states recorded stage by stage.

The paper's curriculum (METHOD.md, "Training") and the probing of a policy FSPA state by FSPA state
(Fig. 5) both start an agent in a given automaton state q. Setting q alone is not enough where the world
must agree with it: in the cooking task's "sausage on the grill, wait" stage the grill has to be on and
the sausage on it. A `StageBank` holds world snapshots recorded while a scripted expert passed through
each stage (every entry into a new joint FSPA state of the agents, and every `every` steps while it
stays), each with the FSPA states of all agents at that moment. `SpecCore.reset` restores one that
matches the requested state, so the world, every agent's automaton state and the observation agree.

A world that supports banks implements two methods (see `tltl_bench.envs.base.BatchedWorld`):

* ``snapshot() -> dict[str, Tensor]``: its full state, every entry with a leading N dimension;
* ``restore(mask, rows: dict[str, Tensor])``: set the environments in `mask` (in order) to those rows.

The bank keeps the rows of all snapshots stacked (``rows[k]`` is (M, ...)) with ``q`` (M, agents), so
it saves to one ``.pt`` file and draws batched.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path

import torch


@dataclass
class StageBank:
    """World snapshots labelled with every agent's FSPA state.

    Attributes:
        agents: agent names (the columns of `q`).
        q: (M, len(agents)) the FSPA state of each agent in each snapshot.
        rows: the world's snapshot entries, each (M, ...).
        meta: how it was recorded (expert, episodes, seed, cache key).
    """

    agents: tuple[str, ...]
    q: torch.Tensor
    rows: dict[str, torch.Tensor]
    meta: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.q.shape[0])

    def states(self, agent: str) -> list[int]:
        """The FSPA states of `agent` that the bank can start in."""
        return sorted(set(self.q[:, self.agents.index(agent)].tolist()))

    def take(self, index: torch.Tensor) -> dict[str, torch.Tensor]:
        """The snapshot rows at `index` (K,), ready for ``world.restore``."""
        return {k: v[index] for k, v in self.rows.items()}

    def draw(
        self, want: Mapping[str, torch.Tensor], need: Mapping[str, torch.Tensor], generator: torch.Generator
    ) -> torch.Tensor:
        """(N,) a snapshot index per environment, −1 where none is needed or none matches.

        ``need[a]`` (N,) marks the environments where agent a must start in ``want[a]`` (N,). Each such
        environment gets a snapshot drawn uniformly among those where every needed agent's state
        matches; failing that, among those where one of them (the first, in agent order, that the bank
        has) matches.
        """
        n = next(iter(want.values())).shape[0]
        out = torch.full((n,), -1, dtype=torch.long)
        cols = {a: self.q[:, self.agents.index(a)] for a in want}
        any_need = torch.zeros(n, dtype=torch.bool)
        for a in want:
            any_need |= need[a]
        u = torch.rand(n, generator=generator)
        for i in torch.nonzero(any_need).flatten().tolist():
            agents = [a for a in want if bool(need[a][i])]
            match = torch.ones(len(self), dtype=torch.bool)
            for a in agents:
                match &= cols[a] == want[a][i]
            if not bool(match.any()):
                for a in agents:
                    match = cols[a] == want[a][i]
                    if bool(match.any()):
                        break
            idx = torch.nonzero(match).flatten()
            if len(idx):
                out[i] = idx[min(int(u[i] * len(idx)), len(idx) - 1)]
        return out

    # -- persistence ---------------------------------------------------------------------------------
    def save(self, path: str | Path) -> None:
        """Write the bank to `path` atomically (a torch ``.pt`` file)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")  # two processes may record the same bank
        torch.save({"agents": list(self.agents), "q": self.q, "rows": self.rows, "meta": self.meta}, tmp)
        tmp.replace(path)

    @classmethod
    def load(cls, path: str | Path) -> StageBank:
        data = torch.load(Path(path), weights_only=True)
        return cls(tuple(data["agents"]), data["q"], dict(data["rows"]), dict(data["meta"]))

    # -- recording -----------------------------------------------------------------------------------
    @classmethod
    def record(
        cls,
        core,
        act: Callable[[], Mapping[str, torch.Tensor]],
        *,
        rounds: int = 1,
        seed: int = 0,
        every: int = 20,
        steps: int | None = None,
        meta: Mapping | None = None,
    ) -> StageBank:
        """Run `act` (the expert: the actions of every agent at the core's current state) in `core` for
        `rounds` resets of all its N environments, snapshotting each environment whenever the agents'
        joint FSPA state changes and every `every` steps while it does not.

        Snapshots where an agent is at its trap, accepts or is done are left out: the bank starts
        episodes in the middle of a task, not at its end.
        """
        agents = tuple(core.agents)
        steps = int(steps or core.horizon)
        qs: list[torch.Tensor] = []
        chunks: list[dict[str, torch.Tensor]] = []
        for r in range(rounds):
            core.reset(seed=seed + r)
            n = core.num_envs
            last_q = torch.full((n, len(agents)), -1, dtype=torch.long)
            since = torch.zeros(n, dtype=torch.long)
            for _t in range(steps + 1):
                q = torch.stack([core.q[a] for a in agents], dim=1)
                live = torch.ones(n, dtype=torch.bool)
                for a in agents:
                    c = core.runtimes[a].compiled
                    live &= ~core.done[a] & ~c.is_trap[core.q[a]] & ~c.accepting[core.q[a]]
                new = (q != last_q).any(dim=1)
                take = live & (new | (since >= every))
                if bool(take.any()):
                    snap = core.world.snapshot()
                    idx = torch.nonzero(take).flatten()
                    chunks.append({k: v[idx].clone() for k, v in snap.items()})
                    qs.append(q[idx].clone())
                since = torch.where(take, torch.zeros_like(since), since + 1)
                last_q = torch.where(take[:, None], q, last_q)
                if not bool(live.any()) or _t == steps:
                    break
                with torch.no_grad():
                    core.step(act())
        if not qs:
            raise RuntimeError("the expert visited no non-trap, non-accepting state to record")
        rows = {k: torch.cat([c[k] for c in chunks]) for k in chunks[0]}
        info = {"rounds": rounds, "seed": seed, "every": every, "num_envs": core.num_envs, **dict(meta or {})}
        return cls(agents, torch.cat(qs), rows, info)


__all__ = ["StageBank"]
