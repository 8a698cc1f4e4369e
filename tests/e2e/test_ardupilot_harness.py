"""vfo_rt.testing.ardupilot: says why it is absent; cleans up the SITL also on failure."""

from __future__ import annotations

import pytest

from vfo_rt.testing import ardupilot


def test_skip_reason_names_what_is_missing(tmp_path, monkeypatch):
    monkeypatch.setenv(ardupilot.ENV_VAR, str(tmp_path))
    why = ardupilot.skip_reason()
    assert why is not None and str(tmp_path) in why and ardupilot.ENV_VAR in why
    (tmp_path / "bin").mkdir()
    (tmp_path / "bin" / "ardurover").write_text("")
    (tmp_path / "bin" / "ardurover").chmod(0o755)
    why = ardupilot.skip_reason()
    assert why is not None and "rover.parm" in why
    with pytest.raises(RuntimeError, match="not found|missing"):
        with ardupilot.running():
            pass


@pytest.mark.skipif(ardupilot.skip_reason() is not None, reason=ardupilot.skip_reason() or "")
def test_sitl_stopped_reaped_and_removed_on_failure():
    seen = {}
    with pytest.raises(KeyError):
        with ardupilot.running(speedup=5) as s:
            seen["sitl"] = s
            assert ardupilot._listening(s.port)
            assert not ardupilot._port_free(s.port)
            raise KeyError("boom")
    s = seen["sitl"]
    assert s.proc.returncode is not None  # reaped
    assert not s.workdir.exists()
    assert ardupilot._port_free(s.port)
