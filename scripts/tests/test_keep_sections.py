"""make paper's regeneration keeps the hand-written sections of a results document, in place."""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "lib"))

import keep_sections as k  # noqa: E402

MARK = k.KEEP_MARK

OLD = (
    "# Results\n\nold preamble\n\n"
    "## Table 1\n\nold 1\n\n"
    f"## Beyond the paper: an ACT\n{MARK}\n\nact text\n\n"
    f"## Reading\n{MARK}\n\nreading text\n\n"
    "## The run\n\nold run\n"
)


def test_kept_sections_return_before_the_section_they_preceded_and_generated_ones_are_replaced() -> None:
    new = "# Results\n\nnew preamble\n\n## Table 1\n\nnew 1\n\n## Figure 3\n\nfig\n\n## The run\n\nnew run\n"
    assert k.merge(OLD, new) == (
        "# Results\n\nnew preamble\n\n## Table 1\n\nnew 1\n\n## Figure 3\n\nfig\n\n"
        f"## Beyond the paper: an ACT\n{MARK}\n\nact text\n\n"
        f"## Reading\n{MARK}\n\nreading text\n\n"
        "## The run\n\nnew run\n"
    )


def test_a_kept_section_whose_follower_is_gone_goes_to_the_end() -> None:
    new = "# Results\n\n## Table 1\n\nnew 1\n"
    assert k.merge(OLD, new) == (
        "# Results\n\n## Table 1\n\nnew 1\n\n"
        f"## Beyond the paper: an ACT\n{MARK}\n\nact text\n\n"
        f"## Reading\n{MARK}\n\nreading text\n"
    )


def test_regenerating_a_merged_document_changes_nothing() -> None:
    new = "# Results\n\n## Table 1\n\nnew 1\n\n## The run\n\nnew run\n"
    once = k.merge(OLD, new)
    assert k.merge(once, new) == once


def test_unmarked_old_sections_are_dropped_and_a_section_the_new_report_has_is_not_doubled() -> None:
    new = f"# R\n\n## Reading\n{MARK}\n\nnew reading\n\n## The run\n\nx\n"
    merged = k.merge(OLD, new)
    assert merged.count("## Reading") == 1
    assert "new reading" in merged and "reading text" not in merged
    assert "old 1" not in merged and "## Table 1" not in merged


def test_a_mark_anywhere_but_under_the_heading_does_not_keep_a_section() -> None:
    old = f"## Table 1\n\ntext {MARK}\n\n## The run\n\nx\n"
    assert k.merge(old, "## The run\n\ny\n") == "## The run\n\ny\n"


def test_the_cli_reads_a_missing_old_document_as_empty(tmp_path: Path, capsys) -> None:
    new = tmp_path / "new.md"
    new.write_text("# R\n")
    assert k.main(["keep_sections.py", str(tmp_path / "absent.md"), str(new)]) == 0
    assert capsys.readouterr().out == "# R\n"
