"""docs/figures/topology.png is drawn from TOPOLOGY (experiments/topology.py): every arrow is a row of it, and
every row that carries data between two services is an arrow."""

from common.protocol.keys import TOPOLOGY
from experiments.topology import HOUSEKEEPING, PLACE, draw


def test_the_picture_draws_exactly_the_data_rows_of_topology(tmp_path):
    drawn = draw(tmp_path / "topology.png")
    assert (tmp_path / "topology.png").stat().st_size > 10_000
    expected = {(p.rstrip("?"), c.rstrip("?")) for link in TOPOLOGY if not link.message.startswith(HOUSEKEEPING)
                for p in link.producers for c in link.consumers
                if p.rstrip("?") in PLACE and c.rstrip("?") in PLACE and p != c}
    assert {(p, c) for p, c, _ in drawn} == expected
    assert ("actor", "learner", "TransitionChunk") in drawn and ("labeler", "potential_trainer", "LabelReply") in drawn
    assert ("potential_trainer", "learner", "Weights(kind=potential)") in drawn
