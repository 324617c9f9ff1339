"""Field types shared by the mission and vehicle schemas: strict numbers, no NaN or infinity."""

from __future__ import annotations

from typing import Annotated

from pydantic import AllowInfNan, BaseModel, ConfigDict, Field, Strict

Num = Annotated[float, Strict(), AllowInfNan(False)]
"""A finite number (int or float in YAML; bool and strings are rejected)."""
Pos = Annotated[Num, Field(gt=0)]
NonNeg = Annotated[Num, Field(ge=0)]
Coord = Annotated[Num, Field(ge=-1e6, le=1e6)]
"""A coordinate, m or m/s: bounded (1000 km) so that no sum or square of them overflows."""
Vec2 = tuple[Coord, Coord]
"""An (x, y) pair in metres or m/s, world frame."""
Int = Annotated[int, Strict()]
PosInt = Annotated[Int, Field(ge=1)]
NonNegInt = Annotated[Int, Field(ge=0)]
Bool = Annotated[bool, Strict()]
Str = Annotated[str, Strict()]


class Section(BaseModel):
    """A mapping in a file: unknown keys are errors, values are frozen after loading."""

    model_config = ConfigDict(extra="forbid", frozen=True)
