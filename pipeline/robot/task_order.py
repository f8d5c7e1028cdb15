"""The FLS peg transfer's surgeme order, as the executor holds the operator's surgemes to it.

A recogniser that names the wrong surgeme (the paper's live system: 30 % of its labels) sends a
label the robot may well be able to execute: a DROP while the ring is still being carried, an
ALIGN_GRASP with the free tool just after the hand-over, a BRING_TOGETHER for the partner. Each
such surgeme, executed, undoes the task (a ring let go over the wrong place, a second ring
grasped), and the operator's recovery costs a reset and a redo, two round trips of the link.
The task's order forbids all of them: each transfer is S1 S2 S3 S4 S5 S6 S7 (one tool picks,
hands the ring over in mid-air, the other places it), so the executor refuses a surgeme that
cannot follow the last one it executed. The refusal moves nothing, and the recogniser's
correction, later in the same surgeme, is executed in its place (the station counts a corrected
mislabel as no error).

Allowed after each executed surgeme (``None``: nothing executed since the start or a reset):

- a transfer begins with S1 (at the start, after a reset, after S7); S1 may be repeated (the
  operator re-aims: the same tool above another ring, or above the same one);
- S2 S3 S4 S5 follow one another, each once;
- S6 follows S5 and may be repeated (re-aimed at another free pole); S7 follows S6;
- a surgeme may stand in for the one before it when that one was **refused** since: S2 for S1,
  S7 for S6 (both named early, from where the operator's reach was heading; the executor then
  approaches the ring or pole itself). Without that refusal, S2 straight after S7 is a
  mislabel sent during the next S1 and S7 straight after S5 one sent during the carry: both
  refused;
- S2 may also stand in for an S1 never sent when the tool is already over the ring that S2
  names (``short_approach``, the caller's geometry): an approach so short that a recogniser
  can miss it, as after a reset that left the tool above the ring.

Only the order is checked here; whether the tools' state allows a surgeme (a DROP with nothing
held) is the executor's own check, made first.
"""

from __future__ import annotations

from types import MappingProxyType

from pipeline.link.messages import SurgemeLabel

L = SurgemeLabel

#: label -> the labels that may follow it (None: nothing executed since the start or a reset)
FOLLOWERS = MappingProxyType({
    None: (L.APPROACH_PEG,),
    L.APPROACH_PEG: (L.APPROACH_PEG, L.ALIGN_GRASP),
    L.ALIGN_GRASP: (L.LIFT,),
    L.LIFT: (L.BRING_TOGETHER,),
    L.BRING_TOGETHER: (L.TRANSFER,),
    L.TRANSFER: (L.APPROACH_POLE,),
    L.APPROACH_POLE: (L.APPROACH_POLE, L.DROP),
    L.DROP: (L.APPROACH_PEG,),
})

#: label -> the surgeme it may stand in for once that one was refused
STANDS_IN_FOR = MappingProxyType({L.ALIGN_GRASP: L.APPROACH_PEG, L.DROP: L.APPROACH_POLE})


class TaskOrder:
    """Where the executor is in the transfer's order (see the module docstring)."""

    def __init__(self) -> None:
        self.last: SurgemeLabel | None = None
        self._refused: set[SurgemeLabel] = set()    # labels refused since ``last`` was executed

    def why_not(self, label: SurgemeLabel, *, short_approach: bool = False) -> str:
        """Why ``label`` cannot follow what was executed ("" if it can). ``short_approach``: the
        tool is already over the ring an S2 names (it may then stand in for an S1 never sent)."""
        allowed = FOLLOWERS[self.last]
        if label in allowed:
            return ""
        skipped = STANDS_IN_FOR.get(label)
        if skipped in allowed and (skipped in self._refused or (label is L.ALIGN_GRASP and short_approach)):
            return ""
        after = "at the start of a transfer" if self.last is None else f"after {self.last.short} {self.last.name}"
        return (f"out of the task's order: {label.short} {label.name} cannot come {after} "
                f"(expected {' or '.join(f'{a.short} {a.name}' for a in allowed)})")

    def executed(self, label: SurgemeLabel) -> None:
        self.last = label
        self._refused.clear()

    def refused(self, label: SurgemeLabel) -> None:
        self._refused.add(label)

    def forget(self) -> None:
        """A reset (or the end of a scripted transfer): the next surgeme begins a transfer."""
        self.last = None
        self._refused.clear()
