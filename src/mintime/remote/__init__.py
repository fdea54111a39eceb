"""The local-remote split's transport: the robot's computer acts, a workstation learns.

    learner = LearnerEndpoint.bind("tcp://0.0.0.0:5555", token)        # workstation
    robot = RobotEndpoint.connect("tcp://workstation:5555", token)     # robot's computer

The robot side calls ``robot.send(transition)`` each step and ``robot.poll()`` each cycle, and
acts with ``robot.latest_policy()``; the learner calls ``learner.poll(timeout)`` for new
transitions, ``learner.ack_persisted(n)`` after each checkpoint and
``learner.publish_policy(version, arrays)``. See docs/remote.md for the wire format, the
authentication and the delivery guarantees.
"""

from mintime.remote.endpoints import LearnerEndpoint, Policy, RobotEndpoint, TransitionBatch
from mintime.remote.wire import (
    AuthenticationError,
    MessageError,
    OversizedMessage,
    TransportError,
    decode,
    encode,
    token_key,
)

__all__ = [
    "AuthenticationError",
    "LearnerEndpoint",
    "MessageError",
    "OversizedMessage",
    "Policy",
    "RobotEndpoint",
    "TransitionBatch",
    "TransportError",
    "decode",
    "encode",
    "token_key",
]
