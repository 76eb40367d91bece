"""The per-trial random streams: trial k of a run seeded s draws from
``np.random.default_rng(np.random.SeedSequence(s, spawn_key=(k,)))``, whatever the chunking or
the number of workers.

numpy builds a trial's SeedSequence and its state in ~30 us; a chunk's states are computed
here together, bit for bit numpy's (SeedSequence's hash and PCG64's seeding in Python
integers, tested draw for draw against numpy), so a trial's generator costs ~6 us. Why this
re-implementation is kept: docs/simulate.md, "The per-trial work outside the physics: streams
built per chunk" (two streams a trial were ~40 us of the ~170 us a sphere trial spent outside
the physics).
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import numpy as np


def trial_rng(seed: int, trial_id: int) -> np.random.Generator:
    """The random generator of trial `trial_id` of a run seeded `seed`: depends on both alone."""
    import numpy as np

    return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(trial_id,)))


# Second spawn-key word of a trial's physics stream (`physics_rng`). Word 1 is the simulate
# stage's trajectory-keep stream (pipeline/simulate/chunk.py), 5 and 11 the explain stage's.
PHYSICS_STREAM = 2


def physics_rng(seed: int, trial_id: int) -> np.random.Generator:
    """The stream trial `trial_id` of a run seeded `seed` draws its physics from (a family's
    variant and spread, `pipeline.sim.physics.Family.draw`): SeedSequence(seed, spawn_key=
    (trial_id, PHYSICS_STREAM)), apart from `trial_rng(seed, trial_id)`, so drawing physics
    never moves the trial's plan or release draws."""
    import numpy as np

    return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(trial_id, PHYSICS_STREAM)))


def trial_rngs(seed: int, trials: Sequence[int], tail: tuple[int, ...] = ()) -> list[np.random.Generator]:
    """``np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(k, *tail)))`` for every k
    of `trials` (``trial_rng(seed, k)`` when `tail` is empty), the same streams draw for draw.

    The seed sequences' states are computed together (`spawned_seed_state`), so a trial's
    generator costs a PCG64 construction (~4 us) instead of a SeedSequence and its state
    (~30 us). Each generator's ``bit_generator.seed_seq`` behaves as that SeedSequence (it is
    built on first use of anything but the state PCG64 asked for: ``spawn`` and the rest).
    """
    import numpy as np

    _register_seed_sequence()
    states = spawned_seed_state(seed, trials, tail)
    return [
        np.random.Generator(np.random.PCG64(_KnownState(state, seed, (int(k), *tail))))
        for k, state in zip(trials, states)
    ]


def first_randoms(seed: int, trials: Sequence[int], tail: tuple[int, ...] = ()) -> list[float]:
    """The first ``random()`` of each generator `trial_rngs(seed, trials, tail)` would return,
    without building them: PCG64's seeding and one step in Python integers (numpy's
    pcg64_set_seed, its 128-bit LCG and XSL-RR output, and next_double; bit for bit, tested)."""
    out = []
    for w0, w1, w2, w3 in spawned_seed_state(seed, trials, tail).tolist():
        inc = ((((w2 << 64) | w3) << 1) | 1) & _M128
        # srandom: state 0, one step, add the initial state, one step; then the draw's step
        s = (((inc + ((w0 << 64) | w1)) & _M128) * _PCG_MULT + inc) & _M128
        s = (s * _PCG_MULT + inc) & _M128
        rot = s >> 122
        x = ((s >> 64) ^ s) & _M64
        raw = ((x >> rot) | (x << (-rot & 63))) & _M64
        out.append((raw >> 11) * _DOUBLE_UNIT)
    return out


# numpy.random.SeedSequence's hash constants (O'Neill's seed_seq_fe, numpy/random/bit_generator.pyx).
_INIT_A, _MULT_A = 0x43B0D7E5, 0x931E8875
_INIT_B, _MULT_B = 0x8B51F9DD, 0x58F38DED
_MIX_L, _MIX_R = 0xCA01F9DD, 0x4973F715
_M32 = 0xFFFFFFFF
_POOL = 4
# PCG64 (numpy): the 128-bit LCG's multiplier; next_double's scale 2**-53.
_PCG_MULT = 0x2360ED051FC65DA44385DF649FCCF645
_M64, _M128 = (1 << 64) - 1, (1 << 128) - 1
_DOUBLE_UNIT = 1.0 / 9007199254740992.0


def _words32(n: int) -> list[int]:
    """An integer as SeedSequence splits it: 32-bit words, lowest first ([0] for 0)."""
    n = int(n)
    if n < 0:
        raise ValueError(f"seed sequence entropy must be non-negative, got {n}")
    words = [n & _M32] if n == 0 else []
    while n > 0:
        words.append(n & _M32)
        n >>= 32
    return words


def spawned_seed_state(seed: int, trials: Sequence[int], tail: tuple[int, ...] = ()) -> np.ndarray:
    """``np.random.SeedSequence(seed, spawn_key=(k, *tail)).generate_state(4, np.uint64)`` for
    every k of `trials`, as the rows of an (n, 4) uint64 array: SeedSequence's mixing done once
    for the seed and on whole columns for the spawn keys (bit for bit numpy's; tested)."""
    import numpy as np

    if isinstance(trials, range) and trials.step == 1 and 0 <= trials.start and trials.stop <= 2**63:
        ks = np.arange(trials.start, max(trials.start, trials.stop), dtype=np.uint64)
    else:
        ks = np.array([int(k) for k in trials], dtype=object)
        if any(k < 0 for k in ks):
            raise ValueError("spawn keys must be non-negative")
        if any(k >= 2**64 for k in ks):  # beyond one uint64 column: numpy's own, one by one
            return np.array([np.random.SeedSequence(seed, spawn_key=(k, *tail)).generate_state(4, np.uint64)
                             for k in ks], dtype=np.uint64).reshape(len(ks), _POOL)
        ks = ks.astype(np.uint64)
    out = np.empty((len(ks), _POOL), dtype=np.uint64)
    wide = ks > _M32  # keys of two words
    tail_words = [w for t in tail for w in _words32(t)]
    for rows, columns in ((~wide, lambda k: [k]), (wide, lambda k: [k & _M32, k >> 32])):
        if rows.any():
            out[rows] = _seed_state(_words32(seed), columns(ks[rows]) + tail_words)
    return out


def _seed_state(run: list[int], key: list) -> np.ndarray:
    """SeedSequence's mix_entropy and generate_state(4, uint64) for the run entropy `run`
    (32-bit words) followed by the spawn-key words `key` (ints, or uint64 columns of words:
    every row the same number of words), as the rows of an (n, 4) uint64 array."""
    import numpy as np

    h = _INIT_A

    def hashmix(v):
        nonlocal h
        v = (v ^ h) & _M32
        h = (h * _MULT_A) & _M32
        v = (v * h) & _M32
        return v ^ (v >> 16)

    def mix(x, y):
        r = (_MIX_L * x - _MIX_R * y) & _M32
        return r ^ (r >> 16)

    # a spawn key pads the run entropy with zeros to the pool size
    run = run + [0] * (_POOL - len(run))
    pool: list = [hashmix(w) for w in run[:_POOL]]
    for src in range(_POOL):
        for dst in range(_POOL):
            if src != dst:
                pool[dst] = mix(pool[dst], hashmix(pool[src]))
    for w in run[_POOL:] + key:
        for dst in range(_POOL):
            pool[dst] = mix(pool[dst], hashmix(w))
    n = max((len(w) for w in pool if isinstance(w, np.ndarray)), default=1)
    h = _INIT_B
    words = []
    for i in range(2 * _POOL):
        v = (np.broadcast_to(np.asarray(pool[i % _POOL], dtype=np.uint64), (n,)) ^ np.uint64(h)) & np.uint64(_M32)
        h = (h * _MULT_B) & _M32
        v = (v * np.uint64(h)) & np.uint64(_M32)
        words.append(v ^ (v >> np.uint64(16)))
    return np.stack([words[2 * j] | (words[2 * j + 1] << np.uint64(32)) for j in range(_POOL)], axis=1)


class _KnownState:
    """A SeedSequence(entropy, spawn_key=key) whose generate_state(4, np.uint64) (what PCG64
    seeds itself from) is already known; anything else asks the real one, built on demand."""

    __slots__ = ("_state", "_entropy", "_key", "_real")

    def __init__(self, state: np.ndarray, entropy: int, key: tuple[int, ...]):
        self._state, self._entropy, self._key, self._real = state, entropy, key, None

    def _seq(self) -> np.random.SeedSequence:
        import numpy as np

        if self._real is None:
            self._real = np.random.SeedSequence(self._entropy, spawn_key=self._key)
        return self._real

    def generate_state(self, n_words: int, dtype: Any = None) -> np.ndarray:
        import numpy as np

        if self._real is None and n_words == _POOL and dtype is np.uint64:
            return self._state.copy()
        return self._seq().generate_state(n_words, np.uint32 if dtype is None else dtype)

    def spawn(self, n_children: int) -> list[np.random.SeedSequence]:
        return self._seq().spawn(n_children)

    def __getattr__(self, name: str) -> Any:  # entropy, spawn_key, pool, state, ...
        return getattr(self._seq(), name)

    def __reduce__(self):
        return _seed_sequence, (self._entropy, self._key, self._seq().n_children_spawned)


def _seed_sequence(entropy: int, key: tuple[int, ...], spawned: int) -> np.random.SeedSequence:
    import numpy as np

    return np.random.SeedSequence(entropy, spawn_key=key, n_children_spawned=spawned)


@functools.cache
def _register_seed_sequence() -> None:
    """Make PCG64 take a _KnownState as a seed sequence (numpy's ABC, registered once)."""
    from numpy.random.bit_generator import ISpawnableSeedSequence

    ISpawnableSeedSequence.register(_KnownState)
