from __future__ import annotations

from sonar_mast3r.eval.benchmark import Row, table_markdown
from sonar_mast3r.eval.report import plot_turbidity


def test_turbidity_table_and_plot(tmp_path):
    rows = [
        Row("A", 0.5, "sonar-mast3r", True, 3, 3, 2.5, -1.0, 4.2, 3.1, 0.91, 10.0),
        Row(
            "H",
            12.39,
            "optical-only",
            False,
            0,
            3,
            None,
            None,
            None,
            None,
            None,
            5.0,
            "tracking never produced a map",
        ),
    ]
    md = table_markdown(rows)
    assert "| A | 0.5 | sonar-mast3r | yes | 3/3 | 2.5 | -1.0 | 4.2 |" in md
    assert "| H | 12.39 | optical-only | no | 0/3 | – |" in md
    series = {
        "sonar-mast3r": [(0.5, 2.5, 0.004), (12.39, 6.0, 0.006)],
        "optical-only": [(0.5, 8.0, 0.01), (12.39, None, None)],
    }
    p = plot_turbidity(series, tmp_path / "t.png")
    assert p.stat().st_size > 10_000
