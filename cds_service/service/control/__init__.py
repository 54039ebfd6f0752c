"""The pure control core: the loop's state and tick, and when a message between ticks is answered.

No transport here: :class:`~cds_service.service.control.loop.ControlLoop` takes decoded
messages and a clock value, and returns commands, status records and rejections
(:mod:`cds_service.service.transport` moves them over Zenoh).
"""

from .loop import MAX_SENDERS, PHASES, ControlLoop, HandIK, LoopState, TickOutput
from .scheduling import Answer, AnswerPolicy

__all__ = ["ControlLoop", "LoopState", "TickOutput", "HandIK", "PHASES", "MAX_SENDERS", "Answer", "AnswerPolicy"]
