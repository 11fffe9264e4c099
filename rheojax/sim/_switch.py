"""When κ switches from +1 (the force set of the dashpots) to -1 (the deformation set):
the criterion as a type.

- :class:`AtTime`: at ``Switch.time`` (default: the release of the moving plate);
- :class:`Never`: the force set throughout;
- :class:`ContactLoss`: when the named instrument lets go of the body (the last node in
  contact with it separates; for a prescribed plate, at its release);
- :class:`SeparationOnset`: when the body starts to separate from it (the first node
  in contact with it lets go, after contact was established; for a prescribed plate,
  at its release).

The two contact criteria switch at an event of the contact loop where the switch names
an instrument, and at a static time where it names a prescribed constraint.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import ClassVar

import equinox as eqx
import numpy as np

from ._constraints import Constraint
from ._errors import ScenarioError

__all__ = [
    "AbstractCriterion",
    "AtTime",
    "Never",
    "ContactLoss",
    "SeparationOnset",
    "CRITERIA",
    "Switch",
]


class AbstractCriterion(eqx.Module):
    """A switching criterion (see the module docstring)."""

    name: ClassVar[str]
    # a contact event (not a time) switches κ where the switch names an instrument
    on_contact: ClassVar[bool] = False
    # the first node that lets go switches, not the last
    first_separation: ClassVar[bool] = False

    def static_time(
        self, switch: Switch, constraints: Sequence[Constraint], force_on: str | None, instrument_names: Sequence[str]
    ) -> float | None:
        """The switch time when it is known before the run (None: never, or at an
        event); ``force_on``: the constraint or instrument a switch without a name
        refers to."""
        name = switch.instrument or force_on
        if name in instrument_names:
            return None  # an event during the run
        try:
            con = next(c for c in constraints if c.name == name)
        except StopIteration:
            have = [c.name for c in constraints] + list(instrument_names)
            raise ScenarioError(
                f"switch.instrument {name!r} is neither a constraint nor an instrument (have {have})"
            ) from None
        if not np.isfinite(con.end):
            raise ScenarioError(
                f"{self.name} switching on prescribed constraint {name!r} needs a release (its end time)"
            )
        return float(con.end)


class AtTime(AbstractCriterion):
    """At ``Switch.time``, or at the release of the first moving constraint."""

    name: ClassVar[str] = "time"

    def static_time(self, switch, constraints, force_on, instrument_names) -> float | None:
        if switch.time is not None:
            return float(switch.time)
        ends = [c.end for c in constraints if c.moving and np.isfinite(c.end)]
        if not ends:
            raise ScenarioError("switch.criterion = 'time' needs switch.time (there is no release to default to)")
        return float(min(ends))


class Never(AbstractCriterion):
    """κ stays +1: the force set throughout."""

    name: ClassVar[str] = "none"

    def static_time(self, switch, constraints, force_on, instrument_names) -> float | None:
        return None


class ContactLoss(AbstractCriterion):
    """When the last node in contact with the instrument lets go."""

    name: ClassVar[str] = "contact-loss"
    on_contact: ClassVar[bool] = True


class SeparationOnset(AbstractCriterion):
    """When the first node in contact with the instrument lets go."""

    name: ClassVar[str] = "separation-onset"
    on_contact: ClassVar[bool] = True
    first_separation: ClassVar[bool] = True


CRITERIA: dict[str, type[AbstractCriterion]] = {c.name: c for c in (AtTime, ContactLoss, SeparationOnset, Never)}
"""The criteria by their names in scenario files."""


@dataclass(frozen=True)
class Switch:
    """When κ switches from +1 (force set) to -1 (deformation set).

    Attributes:
        criterion: an :class:`AbstractCriterion`, or its name: ``"time"``, ``"none"``,
            ``"contact-loss"``, ``"separation-onset"`` (see the module docstring).
        time: the time criterion's switch time (s; default: the release).
        instrument: the instrument (or prescribed constraint) a contact criterion
            watches (default: the one whose force is ``Result.force``).
        after: separations before this time do not switch -- in the dynamic mode an
            instrument that strikes a body can bounce off it for a moment (a real loss
            of contact, but not the release one means).
    """

    criterion: AbstractCriterion | str = "time"
    time: float | None = None
    instrument: str | None = None
    after: float = 0.0

    def __post_init__(self):
        crit = self.criterion
        if isinstance(crit, str):
            if crit not in CRITERIA:
                raise ScenarioError(f"switch.criterion must be {' | '.join(CRITERIA)}, got {crit!r}")
            object.__setattr__(self, "criterion", CRITERIA[crit]())
        elif not isinstance(crit, AbstractCriterion):
            raise ScenarioError(f"switch.criterion must be {' | '.join(CRITERIA)}, got {crit!r}")
        if self.time is not None and not (np.isfinite(self.time) and self.time >= 0):
            raise ScenarioError(f"switch.time must be a finite time >= 0 s, got {self.time}")
        if not (np.isfinite(self.after) and self.after >= 0):
            raise ScenarioError(f"switch.after must be a finite time >= 0, got {self.after}")
        if self.after > 0 and not self.on_contact:
            raise ScenarioError(
                f"switch.after applies to criteria 'contact-loss' and 'separation-onset' only, not {self.name!r}"
            )

    @property
    def rule(self) -> AbstractCriterion:
        """The criterion (a type; ``criterion`` after construction)."""
        assert isinstance(self.criterion, AbstractCriterion)
        return self.criterion

    @property
    def name(self) -> str:
        """The criterion's name in scenario files."""
        return self.rule.name

    @property
    def on_contact(self) -> bool:
        """Whether a contact event (not a time) switches κ."""
        return self.rule.on_contact

    def static_time(
        self, constraints: Sequence[Constraint], force_on: str | None, instrument_names: Sequence[str] = ()
    ) -> float | None:
        """:meth:`AbstractCriterion.static_time` of this switch."""
        return self.rule.static_time(self, constraints, force_on, instrument_names)
