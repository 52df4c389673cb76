"""The control maths of the paper, transport-free, and the drivers that run it in process.

Layer 3 of testudo (see the README's layout): it imports only the scenario model, the messages,
the errors and the record's format below it, never the wire. The re-exports are the parts that
need only numpy; import the others from their modules, so that a process that needs the attack
model (the proxy) does not pay for SciPy and filterpy at start-up (tests/test_layers.py checks
it):

- core (filterpy): one agent, plant (1), transformation (3)-(5), observer (6), predictor
  (7)-(8), protocol (9); simulate: the reference in-process loop of cores;
- theory, design, jump_growth, robust_design, estimation (SciPy): Theorem 1, gains, the
  attacked loop's exact growth, the observer's honest error.
"""

from testudo.agents.batched import simulate_batch as simulate_batch
from testudo.agents.delivery import Delivery as Delivery
from testudo.agents.delivery import Links as Links
from testudo.agents.delivery import fates as fates
from testudo.agents.delivery import inbox as inbox
from testudo.agents.dos import AttackDecision as AttackDecision
from testudo.agents.dos import AttackModel as AttackModel
from testudo.agents.dos import AttackProcess as AttackProcess
from testudo.agents.dos import effective_attack_rate as effective_attack_rate
from testudo.agents.measures import consensus_error as consensus_error
from testudo.agents.measures import diverged as diverged
from testudo.agents.measures import formation_errors as formation_errors
from testudo.agents.measures import noise_floor as noise_floor
from testudo.agents.noise import Stream as Stream
from testudo.agents.predictor import NeighbourPredictor as NeighbourPredictor
from testudo.agents.protocol import PaperProtocol as PaperProtocol
from testudo.agents.protocol import consensus_input as consensus_input
from testudo.agents.transform import DelayFreeTransform as DelayFreeTransform
