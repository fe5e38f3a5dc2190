"""The contract every exercise checker must keep (shared by the checker tests of all notebooks)."""

import pytest

from bikc_lite import checks


def assert_checker_contract(checker, reference, broken, capsys):
    """PASS for the reference, FAILED for a broken version, REFERENCE fallback for a stub, raise when strict."""
    ok = checker(reference)
    assert ok.check.status == "pass" and "PASS" in capsys.readouterr().out
    bad = checker(broken)
    assert bad.check.status == "fail" and "FAILED" in capsys.readouterr().out

    def stub(*args, **kwargs):
        raise NotImplementedError

    fallback = checker(stub)
    assert fallback.check.status == "unsolved" and "REFERENCE" in capsys.readouterr().out
    with pytest.raises(checks.CheckFailed):
        checker(stub, strict=True)
