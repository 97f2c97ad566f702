"""The base of every config section: unknown keys, wrong types and non-finite numbers (nan, inf)
are errors, also on assignment."""

from pydantic import BaseModel, ConfigDict


class Section(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_assignment=True, allow_inf_nan=False)
