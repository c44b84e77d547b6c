"""Claims, the verdict vocabulary, and the report (terminal table, JSON, Markdown).

A :class:`Claim` is one row of ``cbfverify verify``: one statement of the paper
(or of the toolkit about itself), the verdict the toolkit computed for it, and the
evidence. Report format (``--json``)::

    {"version", "seed", "claims": [{"id", "statement", "verdict", "method",
      "states_checked", "evidence", "counterexample", ...}]}
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from cbfverify.errors import InvalidArgument
from cbfverify.output import write_text

__all__ = ["PASSING", "VERDICTS", "Claim", "Report", "Verdict", "combine", "jsonable", "merge"]

Verdict = Literal["proved", "confirmed", "refuted", "reproduced", "not-reproduced", "inconclusive"]
VERDICTS: tuple[str, ...] = ("proved", "confirmed", "refuted", "reproduced", "not-reproduced", "inconclusive")
#: Verdicts under which the statement holds.
PASSING: frozenset[str] = frozenset({"proved", "confirmed", "reproduced"})

Subject = Literal["paper", "toolkit"]


def jsonable(x: Any) -> Any:
    """``x`` with every container made JSON-ready.

    numpy values become Python ones, and non-finite floats their ``repr``: JSON has
    no NaN or inf, so the file stays valid and the value stays visible.
    """
    if isinstance(x, float):
        return x if math.isfinite(x) else repr(x)
    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if hasattr(x, "tolist"):
        return jsonable(x.tolist())
    return x


@dataclass(frozen=True, slots=True)
class Claim:
    """One verdict on one statement.

    Parameters
    ----------
    id
        Stable identifier, e.g. ``"thm-II.2"`` or ``"eq-12"``.
    statement
        The statement checked, as the paper makes it (hypotheses included).
    verdict
        One of :data:`VERDICTS`.
    method
        How the verdict was reached (e.g. ``"sympy"``, ``"exact rational, 10^4 states"``).
    states_checked
        Number of states examined (0 for a purely symbolic proof).
    evidence
        One line a person can read; details go in ``details``.
    counterexample
        A machine-checkable counterexample where the verdict is ``refuted``.
    worst_margin
        The worst value of the checked margin (negative: violated), where one exists.
    subject
        ``"paper"`` for a claim of the paper, ``"toolkit"`` for a self-check of the
        toolkit (a failing self-check is a bug in cbfverify, not a finding).
    details
        Further JSON-ready data (per-stratum counts, tolerances, ...).
    seconds
        Wall time of the check (a timing field: excluded from determinism).
    recheck
        Optional callable re-deriving the verdict from ``counterexample``; see :meth:`recheck_ok`.
    timing_dependent
        ``True`` where the verdict itself is decided by measured time (a latency claim):
        then the whole row is a timing field, outside the same-seed-same-report promise.
    """

    id: str
    statement: str
    verdict: Verdict
    method: str
    states_checked: int = 0
    evidence: str = ""
    counterexample: dict[str, Any] | None = None
    worst_margin: float | None = None
    subject: Subject = "paper"
    details: dict[str, Any] = field(default_factory=dict)
    seconds: float | None = None
    recheck: Callable[[Claim], bool] | None = field(default=None, compare=False, repr=False)
    timing_dependent: bool = False

    def __post_init__(self) -> None:
        if self.verdict not in VERDICTS:
            raise InvalidArgument(f"verdict={self.verdict!r} must be one of {VERDICTS}")
        if self.subject not in ("paper", "toolkit"):
            raise InvalidArgument(f"subject={self.subject!r} must be 'paper' or 'toolkit'")
        if not self.id:
            raise InvalidArgument("id must be a non-empty string")
        if self.states_checked < 0:
            raise InvalidArgument(f"states_checked={self.states_checked!r} must be >= 0")

    @property
    def passed(self) -> bool:
        """Whether the statement holds (verdict in :data:`PASSING`)."""
        return self.verdict in PASSING

    def recheck_ok(self) -> bool | None:
        """Re-derive the verdict from the stored evidence; ``None`` where no re-check exists."""
        return None if self.recheck is None else bool(self.recheck(self))

    def with_seconds(self, seconds: float) -> Claim:
        """A copy with the timing field set."""
        return dataclasses.replace(self, seconds=seconds)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dictionary in the report format."""
        return jsonable(
            {
                "id": self.id,
                "statement": self.statement,
                "verdict": self.verdict,
                "method": self.method,
                "states_checked": int(self.states_checked),
                "evidence": self.evidence,
                "counterexample": self.counterexample,
                "worst_margin": self.worst_margin,
                "subject": self.subject,
                "details": self.details,
                "seconds": self.seconds,
                "timing_dependent": self.timing_dependent,
            }
        )


#: Keys that hold measured time, at any depth of a claim's dictionary.
TIMING_KEYS: frozenset[str] = frozenset({"seconds", "wall_seconds", "elapsed_seconds"})


def _without_timing(x: Any) -> Any:
    if isinstance(x, dict):
        return {k: _without_timing(v) for k, v in x.items() if k not in TIMING_KEYS}
    if isinstance(x, list):
        return [_without_timing(v) for v in x]
    return x


@dataclass(frozen=True, slots=True)
class Report:
    """The result of one ``cbfverify verify`` run."""

    version: str
    seed: int
    claims: tuple[Claim, ...]
    quick: bool = False
    errors: tuple[str, ...] = ()
    #: The run was stopped (Ctrl-C, SIGTERM) before every check finished; ``claims`` holds the finished rows.
    interrupted: bool = False
    #: Run information shown above the table (``key: value``), e.g. ``kernel_cache``.
    meta: Mapping[str, Any] = field(default_factory=dict)

    def claim(self, claim_id: str) -> Claim:
        """The claim with id ``claim_id`` (``KeyError`` if absent)."""
        for c in self.claims:
            if c.id == claim_id:
                return c
        raise KeyError(claim_id)

    @property
    def toolkit_ok(self) -> bool:
        """Every toolkit self-check passed and no check crashed."""
        return not self.errors and all(c.passed for c in self.claims if c.subject == "toolkit")

    def to_dict(self, *, timing: bool = True) -> dict[str, Any]:
        """The report as a dictionary; ``timing=False`` drops the timing fields."""
        claims = [c.to_dict() for c in self.claims]
        if not timing:
            claims = [_without_timing(c) for c in claims]
            for c in claims:
                if c["timing_dependent"]:
                    # Everything a measured time decides is a timing field.
                    for key in ("verdict", "evidence", "worst_margin", "details", "counterexample", "states_checked"):
                        c.pop(key, None)
        return {"version": self.version, "seed": self.seed, "quick": self.quick, "errors": list(self.errors),
                "interrupted": self.interrupted, "meta": jsonable(dict(self.meta)), "claims": claims}

    def write_json(self, path: str | Path) -> None:
        """Write the JSON report to ``path`` atomically (``"-"``: standard output)."""
        write_text(path, json.dumps(self.to_dict(), indent=2, allow_nan=False) + "\n", option="--json")

    def table(self, *, width: int | None = None, wide: bool = False) -> str:
        """A plain-text table: id, verdict, states, worst margin, one-line evidence.

        ``width`` is the line width to fit (the evidence is cut to fit it; 60
        characters of evidence when ``None``); ``wide=True`` keeps the full evidence.
        """
        # TODO(integrator): verdicts' issue-13 table rendering replaces this minimal version.
        rows = [("id", "verdict", "states", "worst margin", "evidence")]
        for c in self.claims:
            wm = "" if c.worst_margin is None else f"{c.worst_margin:.3g}"
            rows.append((c.id, c.verdict, f"{c.states_checked:,}", wm, c.evidence))
        if not wide:
            fixed = sum(max(len(r[i]) for r in rows) + 2 for i in range(4))
            cut = 60 if width is None else max(20, width - fixed)
            rows = [r[:4] + (r[4] if len(r[4]) <= cut else r[4][: cut - 1] + "…",) for r in rows]
        widths = [max(len(r[i]) for r in rows) for i in range(5)]
        lines = ["  ".join(cell.ljust(w) for cell, w in zip(r, widths, strict=True)).rstrip() for r in rows]
        lines.insert(1, "  ".join("-" * w for w in widths))
        for e in self.errors:
            lines.append(f"ERROR {e}")
        if self.interrupted:
            lines.append(f"INTERRUPTED: {len(self.claims)} finished rows only")
        return "\n".join(lines)

    def markdown(self) -> str:
        """The report as a Markdown document."""
        out = [
            f"# cbfverify {self.version} verification report",
            "",
            f"seed {self.seed}{' (quick run)' if self.quick else ''}; {len(self.claims)} claims"
            + (" (**interrupted**: the finished rows only)." if self.interrupted else "."),
            "",
            "| id | verdict | states | worst margin | method | evidence |",
            "|---|---|---:|---:|---|---|",
        ]

        def esc(s: str) -> str:
            return s.replace("|", "\\|").replace("\n", " ")

        for c in self.claims:
            wm = "" if c.worst_margin is None else f"{c.worst_margin:.3g}"
            out.append(
                f"| `{c.id}` | **{c.verdict}** | {c.states_checked:,} | {wm} | {esc(c.method)} | {esc(c.evidence)} |"
            )
        refuted = [c for c in self.claims if c.counterexample]
        if refuted:
            out += ["", "## Counterexamples", ""]
            for c in refuted:
                out += [f"### `{c.id}`", "", esc(c.statement), "", "```json",
                        json.dumps(jsonable(c.counterexample), indent=2), "```", ""]
        if self.errors:
            out += ["", "## Checks that could not run", ""] + [f"- {esc(e)}" for e in self.errors]
        return "\n".join(out) + "\n"

    def write_markdown(self, path: str | Path) -> None:
        """Write the Markdown report to ``path`` atomically (``"-"``: standard output)."""
        write_text(path, self.markdown(), option="--markdown")


#: Precedence when several checks give evidence on one claim id: a failure found by
#: any of them wins; otherwise the strongest positive evidence wins (a proof is not
#: weakened by a sweep that could not certify every state); ``inconclusive`` only
#: when nothing decided.
_PRECEDENCE: tuple[str, ...] = ("refuted", "not-reproduced", "proved", "reproduced", "confirmed", "inconclusive")


def combine(parts: Sequence[Claim]) -> tuple[Claim, str | None]:
    """One claim row from several rows with the same id, and an inconsistency message or ``None``.

    Verdict by :data:`_PRECEDENCE`; states and seconds add up; methods and evidence
    are joined; the first counterexample and the worst margin are kept; each part's
    details are kept under ``details["parts"]``. A ``proved`` part next to a
    ``refuted`` one is a contradiction inside the toolkit (a proof and a sweep
    disagree), reported as the message.
    """
    if len(parts) == 1:
        return parts[0], None
    verdicts = [c.verdict for c in parts]
    verdict = min(verdicts, key=_PRECEDENCE.index)
    problem = None
    if "proved" in verdicts and ("refuted" in verdicts or "not-reproduced" in verdicts):
        problem = f"{parts[0].id}: inconsistent evidence " + ", ".join(f"{c.method}={c.verdict}" for c in parts)
    margins = [c.worst_margin for c in parts if c.worst_margin is not None]
    seconds = [c.seconds for c in parts if c.seconds is not None]
    first = parts[0]
    merged = Claim(
        id=first.id,
        statement=first.statement,
        verdict=verdict,  # type: ignore[arg-type]
        method=" + ".join(c.method for c in parts),
        states_checked=sum(c.states_checked for c in parts),
        evidence="; ".join(c.evidence for c in parts if c.evidence),
        counterexample=next((c.counterexample for c in parts if c.counterexample), None),
        worst_margin=min(margins) if margins else None,
        subject="paper" if any(c.subject == "paper" for c in parts) else "toolkit",
        details={"parts": [{"method": c.method, "verdict": c.verdict, "statement": c.statement,
                            "states_checked": c.states_checked, "evidence": c.evidence, **c.details}
                           for c in parts]},
        seconds=sum(seconds) if seconds else None,
        recheck=next((c.recheck for c in parts if c.recheck), None),
        timing_dependent=any(c.timing_dependent for c in parts),
    )
    return merged, problem


def merge(claims: Iterable[Sequence[Claim]]) -> tuple[tuple[Claim, ...], tuple[str, ...]]:
    """Concatenate claim lists; rows sharing an id are combined by :func:`combine`.

    Returns the claims (in first-seen order) and the inconsistencies found.
    """
    groups: dict[str, list[Claim]] = {}
    for group in claims:
        for c in group:
            groups.setdefault(c.id, []).append(c)
    out, problems = [], []
    for parts in groups.values():
        merged, problem = combine(parts)
        out.append(merged)
        if problem:
            problems.append(problem)
    return tuple(out), tuple(problems)
