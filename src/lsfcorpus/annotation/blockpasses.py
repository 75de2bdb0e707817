"""The composite's Viterbi, forward and backward passes, block by block (eq. 8's structure).

The composite transition matrix of eqs. 7-9 (:func:`lsfcorpus.annotation.composite.
composite_transmat`) is dense inside each class and, across classes, the same for every
source state: ``A[i, j] = probOut / (nbClass - 1) * Pi_concat[j]`` whatever class ``i`` is in.
So a pass needs, per frame, the within-class terms (``n_states`` times the class size) and one
log-sum-exp (or maximum) per class over the other classes, not every pair of states
(:class:`BlockTransitions`; 60 states of 12 classes: about 500 terms per frame, not 3,600).
The kernels share hmmlearn's arithmetic helpers with :mod:`lsfcorpus.annotation.passes` and,
like them, are compiled without ``fastmath``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba as nb
import numpy as np

from lsfcorpus.annotation.passes import _logs, _lse_list, _lse_row

__all__ = ["BlockTransitions", "block_viterbi_forward_backward"]


@dataclass(frozen=True)
class BlockTransitions:
    """A transition matrix that is dense inside blocks of states and shares its exits.

    The composite of eqs. 7-9 (:func:`lsfcorpus.annotation.composite.composite_transmat`) is
    of this form: inside a class, ``(1 - probOut) * A_class``; from any state of another class
    into state ``j``, the same ``probOut / (nbClass - 1) * Pi_concat[j]``. So a pass needs,
    per frame, the within-block terms (``n_states * block size``) and one log-sum-exp (or
    maximum) per block over the others, instead of every pair of states.

    Attributes
    ----------
    startprob : (n_states,) float
    transmat : (n_states, n_states) float
        The dense matrix (its blocks are read; the backtrack reads its columns).
    offsets : (n_blocks + 1,) int
        Block ``c`` holds the states ``offsets[c]:offsets[c + 1]``.
    enter : (n_states,) float
        ``transmat[i, j]`` for every ``i`` outside ``j``'s block.
    """

    startprob: np.ndarray
    transmat: np.ndarray
    offsets: np.ndarray
    enter: np.ndarray

    @classmethod
    def from_dense(
        cls, startprob: np.ndarray, transmat: np.ndarray, block_of_state: np.ndarray
    ) -> BlockTransitions | None:
        """The block form of ``transmat`` for contiguous blocks (``block_of_state``: any
        label per state, equal labels adjacent), or None when the matrix is not of that
        form (an exit probability that depends on the source state)."""
        pi = np.ascontiguousarray(startprob, dtype=float)
        A = np.ascontiguousarray(transmat, dtype=float)
        lab = np.asarray(block_of_state)
        n = pi.size
        if A.shape != (n, n) or lab.shape != (n,):
            return None
        change = np.flatnonzero(lab[1:] != lab[:-1]) + 1
        offsets = np.concatenate([[0], change, [n]]).astype(np.int64)
        if np.unique(lab[offsets[:-1]]).size != offsets.size - 1 or offsets.size < 3:
            return None  # a label in two places (not contiguous), or a single block
        block = np.repeat(np.arange(offsets.size - 1), np.diff(offsets))
        other = block[:, None] != block[None, :]
        first_other = np.where(block == 0, offsets[1], 0)  # a state outside each block
        enter = A[first_other, np.arange(n)]
        if not np.array_equal(np.where(other, A, 0.0), np.where(other, enter[None, :], 0.0)):
            return None
        return cls(pi, A, offsets, np.ascontiguousarray(enter))


@nb.njit(cache=True)
def _others_lse(per_block: np.ndarray, out: np.ndarray, buf: np.ndarray) -> None:
    """``out[c]`` = log-sum-exp of ``per_block`` without block ``c``: prefix and suffix
    log-sums (``buf`` holds the suffixes), one ``logaddexp`` each, instead of a sum over the
    other blocks per block."""
    nb_ = per_block.size
    acc = -np.inf
    for c in range(nb_ - 1, -1, -1):
        buf[c] = acc  # log-sum-exp of the blocks after c
        acc = np.logaddexp(acc, per_block[c])
    acc = -np.inf
    for c in range(nb_):
        out[c] = np.logaddexp(acc, buf[c])
        acc = np.logaddexp(acc, per_block[c])


@nb.njit(cache=True)
def _block_forward(startprob, transmat, offsets, enter, lfp):
    n_frames, n = lfp.shape
    nblk = offsets.size - 1
    log_start = _logs(startprob)
    log_a = _logs(transmat.ravel()).reshape(n, n)
    log_enter = _logs(enter)
    fwd = np.empty((n_frames, n))
    blk_lse = np.empty(nblk)
    oth = np.empty(nblk)
    buf = np.empty(max(nblk, n + 1))
    for i in range(n):
        fwd[0, i] = log_start[i] + lfp[0, i]
    for t in range(1, n_frames):
        for c in range(nblk):
            k = 0
            for i in range(offsets[c], offsets[c + 1]):
                buf[k] = fwd[t - 1, i]
                k += 1
            blk_lse[c] = _lse_list(buf, k)
        _others_lse(blk_lse, oth, buf)
        for c in range(nblk):
            a, b = offsets[c], offsets[c + 1]
            for j in range(a, b):
                k = 0
                for i in range(a, b):
                    buf[k] = fwd[t - 1, i] + log_a[i, j]
                    k += 1
                buf[k] = oth[c] + log_enter[j]
                fwd[t, j] = _lse_list(buf, k + 1) + lfp[t, j]
    return _lse_row(fwd[n_frames - 1]), fwd


@nb.njit(cache=True)
def _block_backward(transmat, offsets, enter, lfp):
    n_frames, n = lfp.shape
    nblk = offsets.size - 1
    log_a = _logs(transmat.ravel()).reshape(n, n)
    log_enter = _logs(enter)
    bwd = np.empty((n_frames, n))
    w = np.empty(n)
    blk_lse = np.empty(nblk)
    oth = np.empty(nblk)
    buf = np.empty(max(nblk, n + 1))
    for i in range(n):
        bwd[n_frames - 1, i] = 0.0
    for t in range(n_frames - 2, -1, -1):
        for j in range(n):
            w[j] = lfp[t + 1, j] + bwd[t + 1, j]
        for c in range(nblk):
            k = 0
            for j in range(offsets[c], offsets[c + 1]):
                buf[k] = log_enter[j] + w[j]
                k += 1
            blk_lse[c] = _lse_list(buf, k)
        _others_lse(blk_lse, oth, buf)
        for c in range(nblk):
            a, b = offsets[c], offsets[c + 1]
            for i in range(a, b):
                k = 0
                for j in range(a, b):
                    buf[k] = log_a[i, j] + w[j]
                    k += 1
                buf[k] = oth[c]
                bwd[t, i] = _lse_list(buf, k + 1)
    return bwd


@nb.njit(cache=True)
def _block_viterbi(startprob, transmat, offsets, enter, lfp):
    n_frames, n = lfp.shape
    nblk = offsets.size - 1
    log_start = _logs(startprob)
    log_a = _logs(transmat.ravel()).reshape(n, n)
    log_enter = _logs(enter)
    lat = np.empty((n_frames, n))
    blk_max = np.empty(nblk)
    for i in range(n):
        lat[0, i] = log_start[i] + lfp[0, i]
    for t in range(1, n_frames):
        for c in range(nblk):
            m = -np.inf
            for i in range(offsets[c], offsets[c + 1]):
                if lat[t - 1, i] > m:
                    m = lat[t - 1, i]
            blk_max[c] = m
        for c in range(nblk):
            om = -np.inf  # best state of the other blocks: max(v + e) = max(v) + e exactly
            for b in range(nblk):
                if b != c and blk_max[b] > om:
                    om = blk_max[b]
            a, b = offsets[c], offsets[c + 1]
            for j in range(a, b):
                m = om + log_enter[j]
                for i in range(a, b):
                    v = lat[t - 1, i] + log_a[i, j]
                    if v > m:
                        m = v
                lat[t, j] = m + lfp[t, j]
    path = np.empty(n_frames, dtype=np.int64)
    best = 0
    for i in range(1, n):
        if lat[n_frames - 1, i] > lat[n_frames - 1, best]:
            best = i
    path[n_frames - 1] = best
    for t in range(n_frames - 2, -1, -1):
        nxt = path[t + 1]
        top = -np.inf
        arg = n - 1
        for i in range(n):
            v = lat[t, i] + log_a[i, nxt]
            if v >= top and v > -np.inf:
                top = v
                arg = i
        path[t] = arg
    return lat[n_frames - 1, best], path


def block_viterbi_forward_backward(
    trans: BlockTransitions, log_frameprob: np.ndarray
) -> tuple[float, np.ndarray, float, np.ndarray, np.ndarray]:
    """:func:`viterbi_forward_backward` for a :class:`BlockTransitions` matrix.

    The Viterbi lattice and path are hmmlearn's to the bit (the maximum over the other blocks'
    states of ``v_i + log enter_j`` is ``max_i v_i + log enter_j`` exactly, rounding being
    monotone). The forward and backward lattices sum by block (each state's log-sum-exp over
    its block's states and one term for all the other blocks), so they equal hmmlearn's to
    rounding (about 1e-15 relative), not bit for bit. Every log-sum-exp is shifted by its own
    maximum, as hmmlearn's: the composite's emissions differ by thousands of nats between
    classes, and a shared shift per block (tried) underflowed whole states to -inf.
    """
    n = trans.startprob.size
    lp = np.ascontiguousarray(log_frameprob, dtype=float)
    if lp.ndim != 2 or lp.shape[1] != n or lp.shape[0] < 1:
        raise ValueError(f"log_frameprob must have shape (n_frames >= 1, {n}), got {lp.shape}")
    args = (trans.startprob, trans.transmat, trans.offsets, trans.enter, lp)
    path_lp, path = _block_viterbi(*args)
    ll, fwd = _block_forward(*args)
    bwd = _block_backward(*args[1:])
    return float(path_lp), path, float(ll), fwd, bwd
