"""The tree file's ``meta`` record (the arrays are specified in ``tet_adaptive_ros.tree.MEMBERS``)."""

from ._compat import pd
from .types import Strict, choice, count, text

Field = pd.Field
FormatName = choice("tet_adaptive_tree")


class HexDigest(text(min_len=64, max_len=64)):
    """A sha256 hex digest."""

    @classmethod
    def validate(cls, value):
        value = super().validate(value)
        if any(c not in "0123456789abcdef" for c in value):
            raise ValueError("must be 64 lowercase hex digits (a sha256)")
        return value


class TreeMeta(Strict):
    """``meta`` of a tree file."""

    format: FormatName = Field(..., description="the format's name")
    version: count(ge=1, le=2) = Field(..., description="format version (this build writes 2 and reads 1 and 2)")
    content_hash: HexDigest = Field(..., description="sha256 over every array and description")
