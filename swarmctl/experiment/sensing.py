"""What the ground controller sees of a batch of episodes' drones, and when its commands act.

This module owns the fast-time link and sensing model (docs/experiments.md, "Link,
sensing and guard"). One observer, the ground controller, sees every drone through
the link, the drone's own state included; per episode and per drone:

* once per update every drone sends its state (position + its estimator's error,
  velocity). The sample arrives ``latency_ms`` + U(0, ``jitter_ms``) later (drawn
  per sample) or, with probability ``loss``, never. A sample that is due between two
  updates is used from the next one; the controller keeps the newest sample it has
  received, so a sample overtaken by a newer one is dropped, and while nothing new
  arrives the last observation persists and ages;
* the position error is first-order Gauss-Markov per axis:
  e[k+1] = phi e[k] + sigma sqrt(1 - phi^2) n[k], phi = exp(-dt / tau), started from
  its stationary law N(0, sigma^2); tau = 0 is white noise;
* the commands cross the link back the same way (independent draws, when
  ``link.commands``); the vehicle flies its newest received command, zero velocity
  (hover) until the first one arrives.

Vectorised over the batch (B, N, D): a ring buffer of the last H sent samples
(H = 1 + the largest delay in updates), each with its arrival update, and the
newest arrived one per drone. Seeded per episode from ``SeedSequence([seed, k])``'s
third child (the first two are the starts and the layout, which stay untouched);
draws come in blocks per episode, so an episode's link is the same in any batch,
chunk or worker, and the three streams (telemetry link, command link, noise) are
independent: switching noise on does not change which samples are lost, and a
higher ``loss`` loses a superset of the samples a lower one loses.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from swarmctl.experiment.spec import LinkSpec, SensingSpec

__all__ = ["CommandLink", "Observation", "ObservedSwarm", "delay_updates", "link_generators"]

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

_NEVER = np.iinfo(np.int64).max // 4  # arrival update of a lost sample
_BLOCK = 64  # updates of random draws per episode and refill


def delay_updates(delay_s: float, dt: float) -> int:
    """Updates until a sample sent ``delay_s`` earlier is in use: ceil(delay / dt), within round-off."""
    return max(0, math.ceil(delay_s / dt - 1e-9))


def link_generators(seed: int, episode: int) -> tuple[np.random.Generator, ...]:
    """Independent generators (telemetry link, command link, position noise) of one episode."""
    child = np.random.SeedSequence([seed, episode]).spawn(3)[2]
    return tuple(np.random.default_rng(s) for s in child.spawn(3))


class _Draws:
    """Per-episode random numbers in blocks of _BLOCK updates: (B, N, width) per update."""

    def __init__(self, gens: Sequence[np.random.Generator], n: int, width: int, normal: bool) -> None:
        self.gens = list(gens)
        self.n = n
        self.width = width
        self.normal = normal
        self.block = np.zeros((len(self.gens), _BLOCK, n, width))
        self.start = -_BLOCK

    def _draw(self, g: np.random.Generator, shape: tuple[int, ...]) -> FloatArray:
        out: FloatArray = g.standard_normal(shape) if self.normal else g.random(shape)
        return out

    def first(self) -> FloatArray:
        """One extra (B, N, width) draw before the first block (the noise's initial state)."""
        return np.stack([self._draw(g, (self.n, self.width)) for g in self.gens])

    def at(self, update: int) -> FloatArray:
        if update >= self.start + _BLOCK:
            self.start = update - update % _BLOCK
            self.block = np.stack([self._draw(g, (_BLOCK, self.n, self.width)) for g in self.gens])
        return self.block[:, update - self.start]

    def keep(self, rows: NDArray[np.intp]) -> None:
        self.gens = [self.gens[int(r)] for r in rows]
        self.block = self.block[rows]


class _Ring:
    """The last H samples of every drone with their arrival updates; the newest arrived one held."""

    def __init__(self, size: int, initial: Sequence[FloatArray], held_update: int) -> None:
        self.size = size
        b, n = initial[0].shape[:2]
        self.values = [np.repeat(a[None], size, axis=0) for a in initial]  # each (H, B, N, D)
        self.sent = np.full(size, -_NEVER, dtype=np.int64)  # update each slot was sent at
        self.arrival = np.full((size, b, n), _NEVER, dtype=np.int64)
        self.held = [a.copy() for a in initial]
        self.held_update = np.full((b, n), held_update, dtype=np.int64)

    def push(self, update: int, values: Sequence[FloatArray], arrival: IntArray) -> None:
        slot = update % self.size
        for ring, v in zip(self.values, values, strict=True):
            ring[slot] = v
        self.sent[slot] = update
        self.arrival[slot] = arrival

    def receive(self, update: int) -> None:
        """Take, per drone, the newest sample due by ``update`` if it is newer than the held one."""
        if self.size == 1:
            newer = self.arrival[0] <= update
            for held, ring in zip(self.held, self.values, strict=True):
                held[newer] = ring[0][newer]
            self.held_update[newer] = self.sent[0]
            return
        sent = np.where(self.arrival <= update, self.sent[:, None, None], -_NEVER)
        slot = sent.argmax(axis=0)  # (B, N)
        newest = np.take_along_axis(sent, slot[None], axis=0)[0]
        newer = newest > self.held_update
        if not newer.any():
            return
        bi, ni = np.nonzero(newer)
        si = slot[bi, ni]
        for held, ring in zip(self.held, self.values, strict=True):
            held[bi, ni] = ring[si, bi, ni]
        self.held_update[bi, ni] = newest[bi, ni]

    def keep(self, rows: NDArray[np.intp]) -> None:
        self.values = [v[:, rows] for v in self.values]
        self.arrival = self.arrival[:, rows]
        self.held = [h[rows] for h in self.held]
        self.held_update = self.held_update[rows]


def _arrivals(update: int, u: FloatArray, link: LinkSpec, dt: float) -> IntArray:
    """Arrival updates of this update's samples from uniforms u (B, N, 2): jitter, loss."""
    delay_s = link.latency_ms / 1000.0 + u[..., 0] * (link.jitter_ms / 1000.0)
    steps = np.maximum(np.ceil(delay_s / dt - 1e-9), 0.0).astype(np.int64)
    arrival: IntArray = np.where(u[..., 1] < link.loss, _NEVER, update + steps)
    return arrival


@dataclass
class Observation:
    """What the controller holds at one update, (B, N, D) / (B, N)."""

    position: FloatArray  # the sample's position, estimator error included
    velocity: FloatArray
    age_s: FloatArray  # now - the sample's send time


class ObservedSwarm:
    """The telemetry side: each drone's samples, delayed, lost and with position error."""

    def __init__(
        self,
        link: LinkSpec,
        sensing: SensingSpec,
        dt: float,
        generators: Sequence[tuple[np.random.Generator, ...]],
        position: FloatArray,
        velocity: FloatArray,
    ) -> None:
        _, n, d = position.shape
        self.link = link
        self.sensing = sensing
        self.dt = dt
        self.draws = _Draws([g[0] for g in generators], n, 2, normal=False) if link.enabled else None
        self.noise_draws = _Draws([g[2] for g in generators], n, d, normal=True) if sensing.enabled else None
        self.noise = np.zeros_like(position)
        self.phi = 0.0
        if self.noise_draws is not None:
            sigma = sensing.gps_noise_m
            tau = sensing.gps_correlation_s
            self.phi = math.exp(-dt / tau) if tau > 0.0 else 0.0
            self.kick = sigma * math.sqrt(1.0 - self.phi * self.phi)
            self.noise = sigma * self.noise_draws.first()  # stationary start
        size = 1 + delay_updates((link.latency_ms + link.jitter_ms) / 1000.0, dt)
        # Before the first update the drones sat at their starts, reported normally:
        # the held sample is the start, as old as the nominal latency.
        nominal = delay_updates(link.latency_ms / 1000.0, dt)
        self.ring = _Ring(size, [position + self.noise, velocity], -nominal)

    def observe(self, update: int, position: FloatArray, velocity: FloatArray) -> Observation:
        """Send the true state of update ``update``; what the controller holds at that update."""
        if self.noise_draws is not None and update > 0:
            self.noise = self.phi * self.noise + self.kick * self.noise_draws.at(update)
        sample = position + self.noise if self.noise_draws is not None else position
        if self.draws is not None:
            arrival = _arrivals(update, self.draws.at(update), self.link, self.dt)
        else:
            arrival = np.full(position.shape[:2], update, dtype=np.int64)
        self.ring.push(update, [sample, velocity], arrival)
        self.ring.receive(update)
        pos, vel = self.ring.held
        age = (update - self.ring.held_update).astype(np.float64) * self.dt
        return Observation(pos.copy(), vel.copy(), age)  # copies: the ring's arrays change in place

    def keep(self, rows: NDArray[np.intp]) -> None:
        for draws in (self.draws, self.noise_draws):
            if draws is not None:
                draws.keep(rows)
        self.noise = self.noise[rows]
        self.ring.keep(rows)


class CommandLink:
    """The command side: each update's commands, delayed and lost on the way to the drones."""

    def __init__(
        self,
        link: LinkSpec,
        dt: float,
        generators: Sequence[tuple[np.random.Generator, ...]],
        shape: tuple[int, int, int],
    ) -> None:
        self.link = link
        self.dt = dt
        self.draws = _Draws([g[1] for g in generators], shape[1], 2, normal=False)
        size = 1 + delay_updates((link.latency_ms + link.jitter_ms) / 1000.0, dt)
        self.ring = _Ring(size, [np.zeros(shape)], -_NEVER)  # hover until a command arrives

    def send(self, update: int, command: FloatArray) -> FloatArray:
        """Send the commands of update ``update``; the commands in force for its step."""
        arrival = _arrivals(update, self.draws.at(update), self.link, self.dt)
        self.ring.push(update, [command], arrival)
        self.ring.receive(update)
        return self.ring.held[0].copy()

    def keep(self, rows: NDArray[np.intp]) -> None:
        self.draws.keep(rows)
        self.ring.keep(rows)
