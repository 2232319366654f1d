"""The CLI's one-line ``error:`` output: user text in it is printed as text, never as markup."""

from __future__ import annotations

import pytest

from sonar_mast3r.cli.main import main


@pytest.mark.parametrize("name", ["run[abc]", "bad[/x]", "[bold]x"])
def test_error_line_keeps_brackets(tmp_path, capsys, name):
    missing = tmp_path / name
    with pytest.raises(SystemExit) as exc:
        main(["info", str(missing)])
    assert exc.value.code == 2
    err = " ".join(capsys.readouterr().err.split())  # rich wraps long lines
    assert err.startswith("error:") and name in err, err
