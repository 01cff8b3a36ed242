"""Every number of reports/README.md and table1.md is rendered from reports/data/, none typed in.

A tiny reproduction (conf/reproduce/tiny.yaml) is built once; its reports/data/ is copied and
every number in it perturbed: every float and integer column of every Parquet file, and every
number in runs.json (the runs' settings, their grid values). The copy is rendered again
(`render`, from the data alone), and every number token of the original text must differ from
the token aligned with it in the re-rendered text, unless it is one of the paper's numbers
(conf/paper.yaml) or sits in one of the few reviewed phrases of ALLOWED below.
"""

from __future__ import annotations

import difflib
import json
import re
import shutil

import polars as pl
import pytest

from pipeline.report import reproduce as R
from pipeline.summary import paper

# Phrases whose numbers are structural, not results (each reviewed; keep this list short).
ALLOWED = [
    r"IROS 2013",                    # the paper's venue and year (the title)
    r"Figs?\. \d+(?:\(\w\))?(?:-\d+)?",  # figure numbers: "Fig. 3(b)", "Figs. 3-5", "Fig. 1"
    r"[Ee]q\. \(\d+\)",              # equation numbers of the paper: "eq. (18)"
    r"[Tt]rial 0",                   # which trial a figure shows (the first), not a measurement
    r"95 %",                         # the confidence level of every interval (a choice of the report)
    r"U\[-2π, 2π\]",                 # the paper's babbling start range (Sec. IV-A), a sims constant
    r"q in \[-π, π\]",               # the paper's words on the test starts, quoted
    r"from π to -π",                 # the wrap-around seam of wrap(q), a definition
    r"a multiple of 2π",             # the upright positions, a definition
    r"both ends of \[-π, π\]",       # the readings' description of our starts
]
# `code spans` are formulas, commands and config text quoted verbatim (overrides, `1/(1-γ)`,
# `w_k = 0.1`): they name a run or a definition, not a result.
CODE = re.compile(r"`[^`]*`")
NUMBER = re.compile(r"(?<![\w.])[-+]?\d+(?:\.\d+)?(?:e[-+]?\d+)?(?![\w])")
TOKEN = re.compile(NUMBER.pattern + r"|[^\s\d+-]+|[+-]")

# Columns perturbed by one factor for every row: they are keys (the cells of a table).
KEY_COLUMNS = {"horizon", "action_term"}


def _paper_tokens() -> set[str]:
    out: set[str] = set()

    def walk(v):
        if isinstance(v, dict):
            for x in v.values():
                walk(x)
        elif isinstance(v, list):
            for x in v:
                walk(x)
        elif isinstance(v, (int, float)) and not isinstance(v, bool):
            out.update({f"{v:.2f}", f"{v:g}", f"{v:.0f}", f"{v:.1f}"})

    walk(paper())
    return out


PAPER = _paper_tokens()


# Two perturbations (factor, row-varying factor, offset, integer step): a number must change
# under at least one, so that a value that happens to round to the same digits is not flagged.
PERTURBATIONS = [(1.37, 0.05, 0.11, 3), (0.61, 0.09, 0.23, 5)]


def _perturb_frame(df: pl.DataFrame, how: tuple, salt: int = 0) -> pl.DataFrame:
    """Floats x -> x (f + g (row mod 4)) + c (1 + row mod 3) (identical values become different,
    small ones move past the printed digits), ints n -> 2n + k, booleans and 0/1 floats flipped
    in every other row (one trial of every pair); key columns by one factor for every row.
    salt (the file's index) moves the factor and the offset, so that two runs with equal values
    (a paired difference of 0) differ after the perturbation."""
    f, g, c, k = how
    f = f + 0.013 * salt
    row = pl.int_range(0, pl.len())
    flip = row % 2 == 0
    exprs = []
    for name, dtype in df.schema.items():
        col = pl.col(name)
        if dtype == pl.Boolean:
            exprs.append(col if name in KEY_COLUMNS else pl.when(flip).then(~col).otherwise(col).alias(name))
        elif dtype.is_float():
            values = set(df[name].drop_nulls().drop_nans().unique().to_list())
            if name in KEY_COLUMNS:
                exprs.append((col * f + c).alias(name))
            elif values and values <= {0.0, 1.0}:
                exprs.append(pl.when(flip).then(1.0 - col).otherwise(col).alias(name))
            else:
                exprs.append((col * (f + g * (row % 4)) + c * (1 + row % 3) + 0.07 * salt).alias(name))
        elif dtype.is_integer():
            exprs.append((col * 2 + k).cast(dtype).alias(name))
        else:
            exprs.append(col)
    return df.select(exprs)


def _perturb_json(v, how: tuple):
    f, _, c, k = how
    if isinstance(v, bool) or v is None or isinstance(v, str):
        return v
    if isinstance(v, int):
        return 2 * v + k
    if isinstance(v, float):
        return v * f + c
    if isinstance(v, list):
        return [_perturb_json(x, how) for x in v]
    return {key: _perturb_json(x, how) for key, x in v.items()}


def _checked(text: str) -> list[str]:
    """The text's tokens, with code spans and the ALLOWED phrases blanked out."""
    text = CODE.sub(" CODE ", text)
    for pattern in ALLOWED:
        text = re.sub(pattern, " ALLOWED ", text)
    return TOKEN.findall(text)


def unchanged_numbers(before: str, after: str) -> list[tuple[str, str]]:
    """(token, context) of the number tokens of `before` aligned with an equal token in `after`."""
    a, b = _checked(before), _checked(after)
    mask = lambda toks: ["#" if NUMBER.fullmatch(t) else t for t in toks]  # noqa: E731
    matcher = difflib.SequenceMatcher(None, mask(a), mask(b), autojunk=False)
    bad = []
    for block in matcher.get_matching_blocks():
        for k in range(block.size):
            x, y = a[block.a + k], b[block.b + k]
            if NUMBER.fullmatch(x) and x == y and x not in PAPER:
                bad.append((x, " ".join(a[max(0, block.a + k - 6): block.a + k + 3])))
    return bad


@pytest.fixture(scope="module")
def reports(tiny_reproduction):
    return tiny_reproduction


@pytest.fixture(scope="module")
def perturbed(reports, tmp_path_factory):
    out = []
    for how in PERTURBATIONS:
        copy = tmp_path_factory.mktemp("perturbed") / "reports"
        shutil.copytree(reports / "data", copy / "data")
        for salt, path in enumerate(sorted((copy / "data").glob("*.parquet"))):
            _perturb_frame(pl.read_parquet(path), how, salt).write_parquet(path)
        runs = copy / "data" / "runs.json"
        runs.write_text(json.dumps(_perturb_json(json.loads(runs.read_text()), how)))
        R.render(copy)
        out.append(copy)
    return out


@pytest.mark.parametrize("name", ["README.md", "table1.md"])
def test_every_number_of_the_text_comes_from_the_data(reports, perturbed, name):
    before = (reports / name).read_text()
    assert len(NUMBER.findall(before)) > (500 if name == "README.md" else 50)
    found = [unchanged_numbers(before, (copy / name).read_text()) for copy in perturbed]
    bad = [x for x in found[0] if all(x in other for other in found[1:])]
    assert not bad, (f"{len(bad)} number(s) of {name} did not follow the data (typed in?): "
                     + " | ".join(context for _, context in bad[:25]))


def test_the_check_finds_a_typed_number():
    # the same template with one number typed in: it is found, the rendered ones are not
    before = "cost 1.23 [0.50, 2.00] after 20 iterations, Fig. 3(b), paper -1.79"
    after = "cost 1.91 [0.77, 2.61] after 20 iterations, Fig. 3(b), paper -1.79"
    assert [token for token, _ in unchanged_numbers(before, after)] == ["20"]


def test_code_spans_and_allowed_phrases_are_not_checked():
    text = "`model.max_iter=1` IROS 2013 eq. (18) 95 % 7"
    assert [t for t in _checked(text) if NUMBER.fullmatch(t)] == ["7"]


def test_the_verbal_claims_follow_the_data(tmp_path):
    """The claims of the differences (the chord makes costs more negative, babbling opens the
    closer, our opened doors cost what the paper's do) are chosen from the numbers: on the
    committed data they read as committed, on data where they do not hold they say what holds
    (they were fixed text, false on the tiny run)."""
    from pipeline.paths import PROJECT_ROOT

    def readme(edit=None):
        reports = tmp_path / ("edited" if edit else "committed") / "reports"
        shutil.copytree(PROJECT_ROOT / "reports" / "data", reports / "data")
        for name, change in (edit or {}).items():
            path = reports / "data" / f"{name}.parquet"
            pl.read_parquet(path).with_columns(change).write_parquet(path)
        R.render(reports)
        return (reports / "README.md").read_text()

    committed = readme()
    assert committed == (PROJECT_ROOT / "reports" / "README.md").read_text()
    claims = ("so it makes costs more negative and more spread", "drives even the closer door open in",
              "which removes much of the data bias", "the capped gap gives the paper's cost scale",
              "mainly because fewer of our trials open the door", "success rates below the paper's",
              "the policy oscillates from one iteration to the next")
    assert all(c in committed for c in claims)
    edited = readme({
        "sens_doors_chord": -pl.col("cost"),                 # the chord now raises the costs
        "babble": pl.when((pl.col("run") == "table1") & (pl.col("label") == "door_pull_closer"))
                    .then(0.1).otherwise(pl.col("max_abs_q")).alias("max_abs_q"),   # the closer stays shut
        "table1": [pl.when(pl.col("label") == "door_pull").then(0.0)    # no pull trial opens the door,
                   .when(pl.col("label") == "door_push").then(1.0)         # every push trial does
                   .otherwise(pl.col("success")).alias("success"),
                   pl.lit(True).alias("converged")]})                      # and every door fit converged
    assert not any(c in edited for c in claims)
    assert "which would make costs more negative and more spread; here the mean cost rises" in edited
    assert "and its s.d. grows (" in edited
    assert "drives the closer door open in 0 of 20 data sets, so our data keep the bias" in edited
    assert "None of our pull trials opens the door, so there is no cost of an opened door" in edited
    assert "success rates beside the paper's (pull, push)" in edited
    assert "converged in 120 of 120 trials. `sens_doors_iter1`" in edited
