"""Manifests and sessions: validation errors name the file, the session and the field."""

from __future__ import annotations

import json

import pytest

from corpus.session import Manifest, SessionError, write_manifest


def _wav(tmp_path, name="a.wav"):
    import numpy as np

    from corpus.speech.audio import write_wav

    return write_wav(tmp_path / name, np.zeros(1600, np.float32))


def test_manifest_resolves_relative_paths_and_defaults(tmp_path):
    _wav(tmp_path)
    p = write_manifest(tmp_path / "m.json", [{"session_id": "s1", "audio": "a.wav", "training_level": "trained"}])
    m = Manifest.load(p)
    (s,) = m.sessions
    assert s.audio_path == (tmp_path / "a.wav").resolve() and s.video_path is None and s.offset_s is None


@pytest.mark.parametrize(
    "entry,field,problem",
    [
        ({"session_id": "s1", "audio": "missing.wav"}, "audio", "file not found"),
        ({"session_id": "s1"}, "audio", "required"),
        ({"session_id": "bad id!", "audio": "a.wav"}, "session_id", "letters"),
        ({"session_id": "s1", "audio": "a.wav", "training_level": "expert"}, "training_level", "not one of"),
        ({"session_id": "s1", "audio": "a.wav", "offset_s": "soon"}, "offset_s", "expected seconds"),
        ({"session_id": "s1", "audio": "a.wav", "vidoe": "x.mp4"}, "vidoe", "unknown field"),
    ],
)
def test_bad_session_fields_are_named(tmp_path, entry, field, problem):
    _wav(tmp_path)
    p = tmp_path / "m.json"
    p.write_text(json.dumps({"sessions": [entry]}))
    with pytest.raises(SessionError, match=rf"m.json: session '.*': field '{field}': .*{problem}"):
        Manifest.load(p)


def test_lenient_load_keeps_good_sessions_and_reports_bad_ones(tmp_path):
    _wav(tmp_path)
    p = write_manifest(
        tmp_path / "m.json", [{"session_id": "good", "audio": "a.wav"}, {"session_id": "gone", "audio": "gone.wav"}]
    )
    m, bad = Manifest.load_lenient(p)
    assert [s.session_id for s in m.sessions] == ["good"]
    assert bad[0][0] == "gone" and "field 'audio'" in bad[0][1]


def test_structural_errors(tmp_path):
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(SessionError, match="bad.json: not valid JSON"):
        Manifest.load(tmp_path / "bad.json")
    _wav(tmp_path)
    p = write_manifest(tmp_path / "dup.json", [{"session_id": "s", "audio": "a.wav"}] * 2)
    with pytest.raises(SessionError, match="duplicated"):
        Manifest.load(p)
    (tmp_path / "x.txt").write_text("hi")
    with pytest.raises(SessionError, match="expected a manifest"):
        Manifest.load(tmp_path / "x.txt")


def test_bare_audio_file_is_a_session(tmp_path):
    a = _wav(tmp_path, "coach 1.wav")
    (s,) = Manifest.load(a).sessions
    assert s.session_id == "coach_1" and s.audio_path == a.resolve() and s.video_path is None


def test_lenient_load_isolates_a_bad_metadata_field_per_session(tmp_path):
    _wav(tmp_path)
    p = write_manifest(
        tmp_path / "m.json",
        [
            {"session_id": "good", "audio": "a.wav"},
            {"session_id": "lvl", "audio": "a.wav", "training_level": "expert"},
            {"session_id": "off", "audio": "a.wav", "offset_s": "soon"},
            {"session_id": "bad id!", "audio": "a.wav"},
            {"session_id": "gone", "audio": "gone.wav"},
        ],
    )
    m, bad = Manifest.load_lenient(p)
    assert [s.session_id for s in m.sessions] == ["good"]
    errors = dict(bad)
    assert list(errors) == ["lvl", "off", "bad id!", "gone"]
    assert "m.json: session 'lvl': field 'training_level': 'expert' is not one of" in errors["lvl"]
    assert "field 'offset_s'" in errors["off"] and "field 'session_id'" in errors["bad id!"]
    assert "field 'audio'" in errors["gone"]
    with pytest.raises(SessionError, match="training_level"):  # the strict loader still refuses the batch
        Manifest.load(p)


@pytest.mark.parametrize(
    "doc,match",
    [
        ({"version": 99}, r"m.json: 'version' 99 is not supported \(supported: 1\)"),
        ({"version": True}, r"m.json: 'version' True is not supported"),
        ({"version": 1, "notes": "x", "sesions": []}, r"m.json: unknown top-level key 'sesions'.*supported.*version 1"),
    ],
)
def test_unknown_top_level_keys_and_versions_are_refused(tmp_path, doc, match):
    _wav(tmp_path)
    (tmp_path / "m.json").write_text(json.dumps({**doc, "sessions": [{"session_id": "s", "audio": "a.wav"}]}))
    for load in (Manifest.load, Manifest.load_lenient):
        with pytest.raises(SessionError, match=match):
            load(tmp_path / "m.json")


def test_non_finite_offset_is_refused(tmp_path):
    _wav(tmp_path)
    for v in ("NaN", "Infinity", "-Infinity"):
        (tmp_path / "m.json").write_text('{"sessions": [{"session_id": "s", "audio": "a.wav", "offset_s": %s}]}' % v)
        with pytest.raises(SessionError, match=r"field 'offset_s': .*finite"):
            Manifest.load(tmp_path / "m.json")
        (m, bad) = Manifest.load_lenient(tmp_path / "m.json")
        assert not m.sessions and "finite" in bad[0][1]
