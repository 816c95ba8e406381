"""Rounds lost before the fuser (a beacon_seq gap) are counted, not silent; a counter that jumped
or went back is not counted as loss."""

from __future__ import annotations

import numpy as np

from cofuse.shared.tracking.assembler import EpochAssembler
from cofuse.shared.messages import RssBatch
from cofuse.shared.tracking.pipeline import formation_counts
from cofuse.shared.tracking.rounds import SEQ_MODULUS

PERIOD = 100_000_000  # 10 Hz
T0 = 1_700_000_000_000_000_000


def batch(node: str, seq: int, t_ns: int) -> RssBatch:
    return RssBatch(t_ns=t_ns, gateway="gw", formation="f", node=node, beacon_seq=seq,
                    rn=["r0", "r1", "r2"], rss_dbm=[-50.0, -60.0, -70.0])


def feed(assembler: EpochAssembler, rounds: list[tuple[int, int]]) -> int:
    """Both nodes' batches of each (seq, t_ns); the epochs released."""
    epochs = []
    for seq, t_ns in rounds:
        for node in ("a", "b"):
            epochs += assembler.add(batch(node, seq % SEQ_MODULUS, t_ns))
    return len(epochs)


def test_skipped_sequence_numbers_count_as_missing_rounds_across_the_wrap():
    assembler = EpochAssembler("f", ["a", "b"], ["r0", "r1", "r2"])
    seqs = [SEQ_MODULUS - 3, SEQ_MODULUS - 2, SEQ_MODULUS + 2, SEQ_MODULUS + 3, SEQ_MODULUS + 7]
    assert feed(assembler, [(s, T0 + (s - seqs[0]) * PERIOD) for s in seqs]) == 5
    assert assembler.round_counters.missing_rounds == 3 + 3
    assert assembler.round_counters.partial_rounds == 0


def test_a_jump_or_a_restart_of_the_counter_is_not_counted_as_loss():
    assembler = EpochAssembler("f", ["a", "b"], ["r0", "r1", "r2"])
    # 1 -> 2, then a jump of 20 000 within 100 ms (a reboot, a forged number), then back to 3.
    rounds = [(1, T0), (2, T0 + PERIOD), (20_002, T0 + 2 * PERIOD), (3, T0 + 3 * PERIOD)]
    assert feed(assembler, rounds) == 4
    counters = assembler.round_counters
    assert counters.missing_rounds == 0 and counters.sequence_restarts == 1


def test_missing_rounds_are_reported_under_one_name_by_both_programs():
    from cofuse.shared.ekf import FilterSettings
    from cofuse.shared.pathloss import PAPER_LOG
    from cofuse.shared.tracking.formation import FormationTracker

    assembler = EpochAssembler("f", ["a", "b"], ["r0", "r1", "r2"])
    feed(assembler, [(1, T0), (5, T0 + 4 * PERIOD)])
    tracker = FormationTracker(FilterSettings(D=2), np.eye(3, 2), np.zeros((2, 2)), PAPER_LOG)
    assert formation_counts(assembler, tracker)["missing_rounds"] == 3
