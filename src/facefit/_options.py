"""Keyword options as frozen dataclasses, with unknown names rejected."""

from __future__ import annotations

import dataclasses

from facefit.errors import InvalidInputError


class KeywordOptions:
    """Mixin for an options dataclass: ``Options.from_kwargs(**options)``."""

    @classmethod
    def from_kwargs(cls, **options):
        """Build the options, naming any unknown keyword and listing the valid ones."""
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(options) - names)
        if unknown:
            raise InvalidInputError(f"unknown option(s) {unknown}; valid options: "
                                    f"{sorted(names)}")
        return cls(**options)
