"""The comparisons results.py prints as claim lines, read from results/claims.json (one per question the write-up,
docs/EXPERIMENTS.md, argues).

claims.json is {"groups": [{"question": ..., "claims": [record, ...]}, ...]}: the claims in the order they are
printed, grouped under the question (the study) they answer. A record, one line per claim:
    {"a": SIDE, "b": SIDE, "measures": what a - b measures, "column": "Avg" | "Spatial" | "Object" | "Goal" | "Long",
     "paper": [row, row] of results.PAPER_LIBERO (the paper's a - b on its averages), or null where the paper makes
     no such comparison}
SIDE is one file stem (results/sim/, results/studies/ or results/superseded/, found by stem wherever it lives) or
a list of stems pooled (results.claim_side: every file's episodes added up); the list is written out in full, e.g.
one policy on new layouts 0-39 is [stem, stem_seed10, stem_seed20]. results.py prints a - b in points with both 95 %
intervals and, where the two sides ran the same episodes, the paired count and McNemar test.

    python -m analysis.results --claims my_claims.json      # another list (the default: results/claims.json)
"""
from __future__ import annotations

from dataclasses import dataclass

from sim.results_format import check_schema

COLUMN_NAMES = ("Spatial", "Object", "Goal", "Long", "Avg")


@dataclass(frozen=True)
class Claim:
    a: str | tuple[str, ...]  # a stem, or the stems pooled
    b: str | tuple[str, ...]
    measures: str  # what a - b measures, the claim line's text
    column: str  # the column compared, one of COLUMN_NAMES
    paper: tuple[str, str] | None  # the paper's pair of results.PAPER_LIBERO rows, None where it has none


def side(v, where: str) -> str | tuple[str, ...]:
    if isinstance(v, str) and v:
        return v
    if isinstance(v, list) and v and all(isinstance(s, str) and s for s in v):
        return tuple(v)
    raise ValueError(f"{where}: a side is a file stem or a non-empty list of stems, not {v!r}")


def claim(rec: dict, where: str, paper_rows) -> Claim:
    check_schema(rec, {"measures": str, "column": str}, where)
    if set(rec) != {"a", "b", "measures", "column", "paper"}:
        raise ValueError(f"{where}: keys {sorted(rec)}, expected a, b, measures, column, paper")
    if rec["column"] not in COLUMN_NAMES:
        raise ValueError(f"{where}: column {rec['column']!r}, expected one of {', '.join(COLUMN_NAMES)}")
    pair = rec["paper"]
    if pair is not None and not (isinstance(pair, list) and len(pair) == 2 and set(pair) <= set(paper_rows)):
        raise ValueError(f"{where}: paper {pair!r}, expected null or two of {', '.join(paper_rows)}")
    return Claim(side(rec["a"], where), side(rec["b"], where), rec["measures"], rec["column"],
                 tuple(pair) if pair else None)


def parse(d: dict, paper_rows) -> list[Claim]:
    """The claims of a loaded claims.json, in order -> ValueError naming the bad record (results.load_claims reads
    the file and turns that into one line naming it)."""
    check_schema(d, {"groups": [{"question": str, "claims": list}]}, "claims")
    return [claim(rec, f"groups[{g}].claims[{c}]", paper_rows)
            for g, group in enumerate(d["groups"]) for c, rec in enumerate(group["claims"])]
