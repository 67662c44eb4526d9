"""Row names (``row_names``): built in one place, and our rows of the paper's methods meet the paper's table."""

from distillpose_jax import row_names
from distillpose_jax.eval.paper import PAPER_TABLES, paper_value


def test_our_rows_of_the_papers_methods_meet_its_table_and_ours_do_not():
    ours = [row_names.NNNET] + [row_names.pretrained(layer) for layer in (4, 3, 2, 1)] + \
        [row_names.finetuned(v) for v in ("PL+PA", "PL+PA+H", "PL+PF+H")]
    for table in PAPER_TABLES:
        for name in ours:
            assert paper_value(table, row_names.paper_row(name), "average") is not None, (table, name)
        for name in (row_names.THUMBNAIL, row_names.DISTILLED, row_names.PL_FINETUNED,
                     row_names.variant("L1 (PL+PA+H)", head_step=0.5)):
            assert paper_value(table, row_names.paper_row(name), "average") is None, (table, name)


def test_extra_rows_say_what_they_add():
    assert row_names.variant("L1 (PL+PA+H)") == "L1 (PL+PA+H)"
    assert row_names.variant("L1 (PL+PA+H)", head_step=0.5) == "L1 (PL+PA+H), half step"
    assert row_names.variant("L1 (PL)", head_step=0.3, gate=0.05, top_k=10) == "L1 (PL), top-10 fusion, step 0.3, gated"
    pnp = row_names.variant("L1 (PL+PA+H)", pnp_points=row_names.points(depth=False, triangulated=True),
                            pnp_notes=("one pass",))
    assert pnp == "L1 (PL+PA+H), PnP on triangulated points (one pass)"
    assert row_names.points(depth=True, triangulated=False) == "database depth"
    assert row_names.points(depth=True, triangulated=True) == "depth and triangulated points"
    assert row_names.finetuned(None) == "L1 (PL, fine-tuned)" and row_names.finetuned("PL+PA+H") == "L1 (PL+PA+H)"
    assert row_names.ensemble(["L1 (PL+PA+H)"] * 3) == "L1 (PL+PA+H), ensemble of 3"
    assert row_names.ensemble(["L1 (PL)", "L1 (PL+PA+H)", "L1 (PL)"]) == "ensemble of 3: L1 (PL), L1 (PL+PA+H)"
