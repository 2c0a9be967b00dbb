"""Sessions (.npz layout and .lfhs), annotations and gains TOML: round trips and validation."""

from __future__ import annotations

import io
import json
import zipfile
from pathlib import Path

import numpy as np
import pytest

from lfh_casadi.cli import inputs as session_io
from lfh_casadi.errors import LfhError, ValidationError
from lfh_casadi.qp import forces
from lfh_casadi.session import files
from lfh_casadi.session import model as S
from lfh_casadi.session.model import Annotations, Session
from tests.support.problems import tiny_arrays

FIELDS = ("t", "x_p", "x_v", "x_vd", "u_ref", "h", "grad_h", "hess_h", "group", "group_names",
          "theta0", "k_f", "theta_bounds", "dt_ref")


def assert_same_session(a: Session, b: Session) -> None:
    for name in FIELDS:
        va, vb = getattr(a, name), getattr(b, name)
        if isinstance(va, np.ndarray):
            assert va.dtype.kind == vb.dtype.kind, name
            np.testing.assert_array_equal(va, vb, err_msg=name)
        else:
            assert va == vb, name
    if a.annotations is None:
        assert b.annotations is None
    else:
        for name in ("t", "rho"):
            np.testing.assert_array_equal(getattr(a.annotations, name),
                                          getattr(b.annotations, name))
        assert a.annotations.length_scale == b.annotations.length_scale
        assert a.annotations.noise == b.annotations.noise


def field_of(excinfo) -> str:
    return excinfo.value.field


# ------------------------------------------------------------ round trips


@pytest.mark.parametrize("with_annotations", [True, False])
def test_lfhs_round_trip_keeps_every_field(tmp_path, arrays, with_annotations):
    s = S.from_arrays(arrays)
    if not with_annotations:
        s = s.with_annotations(None)
    back = S.load(S.save(s, tmp_path / "a.lfhs"))
    assert_same_session(s, back)
    assert back.source == str(tmp_path / "a.lfhs")


@pytest.mark.parametrize("d", [2, 3])
def test_npz_round_trip_keeps_every_field(tmp_path, d):
    s = S.from_arrays(tiny_arrays(d=d, seed=d))
    for loader in (S.load, S.load_npz, session_io.load_any):
        assert_same_session(s, loader(S.save_npz(s, tmp_path / "a.npz")))


def test_npz_round_trip_without_optional_keys(tmp_path, arrays):
    for k in ("dt_ref", "theta_bounds", "annot_t", "annot_rho", "gp_length_scale", "gp_noise"):
        del arrays[k]
    s = S.from_arrays(arrays)
    assert s.dt_ref is None and s.annotations is None
    assert s.theta_bounds == S.DEFAULT_THETA_BOUNDS
    assert_same_session(s, S.load(S.save_npz(s, tmp_path / "b.npz")))
    assert_same_session(s, S.load(S.save(s, tmp_path / "b.lfhs")))


def test_lfhs_stores_rows_ragged_and_keeps_each_samples_rows(tmp_path, arrays):
    # slots used out of order: the ragged format keeps the rows of every sample
    # (in slot order) and the forces, not the padding
    perm = np.array([2, 0, 1])
    for k in ("h", "grad_h", "hess_h", "group"):
        arrays[k] = arrays[k][:, perm]
    s = S.from_arrays(arrays)
    back = S.load(S.save(s, tmp_path / "c.lfhs"))
    for j in range(s.n):
        u, ub = s.used[j], back.used[j]
        assert u.sum() == ub.sum()
        for k in ("h", "grad_h", "hess_h", "group"):
            np.testing.assert_array_equal(getattr(s, k)[j][u], getattr(back, k)[j][ub])
    f, fb = forces.solve(s, s.theta0), forces.solve(back, back.theta0)
    np.testing.assert_allclose(fb.force, f.force, rtol=0, atol=1e-12)


def test_synthetic_session_round_trips_through_both_formats(tmp_path, small_session):
    s, _ = small_session
    via_npz = S.load(S.save_npz(s, tmp_path / "s.npz"))
    assert_same_session(s, via_npz)
    via_lfhs = S.load(S.save(s, tmp_path / "s.lfhs"))
    f = forces.solve(s, s.theta0).force
    np.testing.assert_allclose(forces.solve(via_lfhs, via_lfhs.theta0).force, f, rtol=0, atol=1e-12)


def test_save_leaves_no_temporary_file(tmp_path, arrays):
    S.save(S.from_arrays(arrays), tmp_path / "x.lfhs")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["x.lfhs"]


# ------------------------------------------------------------ validation


def bad(arrays: dict, **changes) -> dict:
    out = dict(arrays)
    out.update(changes)
    return out


@pytest.mark.parametrize("key,make", [
    ("x_v", lambda a: a["x_v"][:, :2]),
    ("x_p", lambda a: a["x_p"][:-1]),
    ("u_ref", lambda a: a["u_ref"][..., None]),
    ("h", lambda a: a["h"][:, :2]),
    ("grad_h", lambda a: a["grad_h"][..., :2]),
    ("hess_h", lambda a: a["hess_h"][:, :, 0]),
    ("group", lambda a: a["group"][:-1]),
    ("theta0", lambda a: a["theta0"][:1]),
    ("t", lambda a: a["t"][:, None]),
    ("theta_bounds", lambda a: np.array([0.1, 1.0, 5.0])),
])
def test_wrong_shapes_name_the_key(arrays, key, make):
    with pytest.raises(ValidationError) as exc:
        S.from_arrays(bad(arrays, **{key: make(arrays)}))
    assert field_of(exc) == key
    assert "shape" in str(exc.value)


@pytest.mark.parametrize("key", ["h", "grad_h", "hess_h"])
def test_nan_in_a_used_slot_names_the_key_sample_and_slot(arrays, key):
    a = arrays[key].copy()
    a[2, 1] = np.nan  # sample 2 uses slots 0 and 1
    assert arrays["group"][2, 1] >= 0
    with pytest.raises(ValidationError) as exc:
        S.from_arrays(bad(arrays, **{key: a}))
    assert field_of(exc) == key
    assert "sample 2, slot 1" in str(exc.value)


@pytest.mark.parametrize("key", ["x_v", "u_ref", "t"])
def test_non_finite_vectors_name_the_key(arrays, key):
    a = arrays[key].astype(float).copy()
    a[3] = np.inf
    with pytest.raises(ValidationError) as exc:
        S.from_arrays(bad(arrays, **{key: a}))
    assert field_of(exc) == key


def test_nan_in_an_unused_slot_is_accepted_and_zeroed(arrays, tmp_path):
    assert arrays["group"][1, 2] == -1
    for key in ("h", "grad_h", "hess_h"):
        arrays[key] = arrays[key].copy()
        arrays[key][1, 2] = np.nan
    s = S.from_arrays(arrays)
    assert s.h[1, 2] == 0.0
    assert np.all(s.grad_h[1, 2] == 0.0) and np.all(s.hess_h[1, 2] == 0.0)
    assert np.all(np.isfinite(s.h)) and np.all(np.isfinite(s.grad_h))
    np.savez(tmp_path / "nan.npz", **arrays)
    assert S.load(tmp_path / "nan.npz").h[1, 2] == 0.0


@pytest.mark.parametrize("gid", [2, 7, -2])
def test_group_id_out_of_range_names_group(arrays, gid):
    g = arrays["group"].copy()
    g[0, 0] = gid
    with pytest.raises(ValidationError) as exc:
        S.from_arrays(bad(arrays, group=g))
    assert field_of(exc) == "group"
    assert str(gid) in str(exc.value)


def test_non_integer_group_ids_are_rejected(arrays):
    with pytest.raises(ValidationError) as exc:
        S.from_arrays(bad(arrays, group=arrays["group"] + 0.5))
    assert field_of(exc) == "group"


@pytest.mark.parametrize("k", [1, 4])
def test_non_increasing_times_name_t_and_the_index(arrays, k):
    t = arrays["t"].copy()
    t[k + 1] = t[k]
    with pytest.raises(ValidationError) as exc:
        S.from_arrays(bad(arrays, t=t))
    assert field_of(exc) == "t"
    assert f"t[{k}]" in str(exc.value)


def test_decreasing_times_are_rejected(arrays):
    with pytest.raises(ValidationError) as exc:
        S.from_arrays(bad(arrays, t=arrays["t"][::-1].copy()))
    assert field_of(exc) == "t"


@pytest.mark.parametrize("rho", [-0.1, np.nan])
def test_negative_or_nan_rho_names_annot_rho(arrays, rho):
    with pytest.raises(ValidationError) as exc:
        S.from_arrays(bad(arrays, annot_rho=np.array([1.0, rho])))
    assert field_of(exc) == "annot_rho"


@pytest.mark.parametrize("r", [0.0, -1.0, np.inf])
def test_non_positive_length_scale_names_gp_length_scale(arrays, r):
    with pytest.raises(ValidationError) as exc:
        S.from_arrays(bad(arrays, gp_length_scale=np.array(r)))
    assert field_of(exc) == "gp_length_scale"


def test_zero_rho_is_a_valid_edit(arrays):
    s = S.from_arrays(bad(arrays, annot_rho=np.array([0.0, 2.0])))
    np.testing.assert_array_equal(s.annotations.rho, [0.0, 2.0])


@pytest.mark.parametrize("key,value", [
    ("theta0", np.array([[1.0, 0.0], [1.0, 1.0]])),
    ("theta0", np.array([[1.0, np.nan], [1.0, 1.0]])),
    ("k_f", np.array(0.0)),
    ("k_f", np.array(np.nan)),
    ("theta_bounds", np.array([2.0, 1.0])),
    ("theta_bounds", np.array([0.0, 1.0])),
    ("dt_ref", np.array(-0.1)),
    ("gp_noise", np.array(-1e-3)),
    ("group_names", np.array(["a", "a"])),
])
def test_invalid_scalars_name_the_key(arrays, key, value):
    with pytest.raises(ValidationError) as exc:
        S.from_arrays(bad(arrays, **{key: value}))
    assert field_of(exc) == key


@pytest.mark.parametrize("key", S._NPZ_REQUIRED)
def test_missing_required_key_names_it(arrays, key, tmp_path):
    del arrays[key]
    with pytest.raises(ValidationError) as exc:
        S.from_arrays(arrays)
    assert field_of(exc) == key
    assert "missing" in str(exc.value)
    np.savez(tmp_path / "m.npz", **arrays)
    with pytest.raises(ValidationError) as exc:
        S.load(tmp_path / "m.npz")
    assert field_of(exc) == key
    assert exc.value.source == str(tmp_path / "m.npz")


def test_annotation_times_without_scales_are_rejected(arrays):
    del arrays["annot_rho"]
    with pytest.raises(ValidationError) as exc:
        S.from_arrays(arrays)
    assert field_of(exc) == "annot_t"


def test_unknown_keys_are_ignored(arrays, tmp_path):
    ref = S.from_arrays(arrays)
    arrays["camera_frames"] = np.zeros((2, 4, 4))
    arrays["note"] = np.array("hello")
    assert_same_session(ref, S.from_arrays(arrays))
    np.savez(tmp_path / "u.npz", **arrays)
    assert_same_session(ref, S.load(tmp_path / "u.npz"))


def test_validation_errors_from_a_file_name_the_file(arrays, tmp_path):
    arrays["x_v"] = arrays["x_v"][:, :2]
    np.savez(tmp_path / "bad.npz", **arrays)
    with pytest.raises(ValidationError) as exc:
        S.load(tmp_path / "bad.npz")
    assert field_of(exc) == "x_v"
    assert str(tmp_path / "bad.npz") in str(exc.value)


# ------------------------------------------------------------ .lfhs contents


def rewrite_lfhs(src: Path, dst: Path, meta_change=None, drop=(), replace_arrays=None) -> Path:
    """Copy a .lfhs with its session.json edited / arrays dropped or replaced."""
    with zipfile.ZipFile(src) as z:
        meta = json.loads(z.read("session.json"))
        arrs = {n: z.read(n) for n in z.namelist() if n.endswith(".npy")}
    if meta_change:
        meta_change(meta)
    for name, a in (replace_arrays or {}).items():
        buf = io.BytesIO()
        np.save(buf, a)
        arrs[f"{name}.npy"] = buf.getvalue()
    with zipfile.ZipFile(dst, "w") as z:
        z.writestr("session.json", json.dumps(meta))
        for n, b in arrs.items():
            if n[:-4] not in drop:
                z.writestr(n, b)
    return dst


@pytest.fixture
def lfhs_file(tmp_path, arrays) -> Path:
    return S.save(S.from_arrays(arrays), tmp_path / "ok.lfhs")


@pytest.mark.parametrize("key,change", [
    ("format", lambda m: m.update(format="something-else")),
    ("version", lambda m: m.update(version=99)),
    ("theta0", lambda m: m.update(theta0=[[1.0, 2.0]])),
    ("theta0", lambda m: m.pop("theta0")),
    ("k_f", lambda m: m.update(k_f=-2.0)),
    ("k_f", lambda m: m.pop("k_f")),
    ("annot_rho", lambda m: m["annotations"].update(rho=[1.0, -1.0])),
    ("gp_length_scale", lambda m: m["annotations"].update(length_scale=0.0)),
    ("annotations", lambda m: m["annotations"].pop("rho")),
    ("annotations", lambda m: m.update(annotations={"t": [0.1], "rho": "many"})),
    ("theta_bounds", lambda m: m.update(theta_bounds=[1.0])),
])
def test_bad_lfhs_metadata_names_the_key(lfhs_file, tmp_path, key, change):
    path = rewrite_lfhs(lfhs_file, tmp_path / "bad.lfhs", meta_change=change)
    with pytest.raises(ValidationError) as exc:
        S.load(path)
    assert field_of(exc) == key
    assert exc.value.source == str(path)


@pytest.mark.parametrize("name", ["t", "x_v", "row_ptr", "h", "grad_h", "hess_h", "group"])
def test_array_missing_from_lfhs_names_it(lfhs_file, tmp_path, name):
    path = rewrite_lfhs(lfhs_file, tmp_path / "bad.lfhs", drop=(name,))
    with pytest.raises(ValidationError) as exc:
        S.load(path)
    assert field_of(exc) == name


@pytest.mark.parametrize("name,value", [
    ("row_ptr", np.array([0, 3, 1, 2, 3, 4, 5])),
    ("row_ptr", np.array([0, 1, 2])),
    ("h", np.zeros(2)),
    ("grad_h", np.zeros((2, 3))),
    ("group", np.full(9, 5)),
])
def test_inconsistent_lfhs_arrays_name_the_key(lfhs_file, tmp_path, name, value):
    path = rewrite_lfhs(lfhs_file, tmp_path / "bad.lfhs", replace_arrays={name: value})
    with pytest.raises(ValidationError) as exc:
        S.load(path)
    assert field_of(exc) == name


def corruptions(blob: bytes):
    yield "truncated to half", blob[: len(blob) // 2]
    yield "truncated by 10 bytes", blob[:-10]
    yield "empty", b""
    yield "not a zip", b"hello, this is not a session\n" * 10
    mid = bytearray(blob)
    for k in range(len(mid) // 3, len(mid) // 3 + 64):
        mid[k] ^= 0x5A
    yield "bytes flipped inside", bytes(mid)
    yield "junk json", None


def test_truncated_or_corrupt_files_raise_validation_error(lfhs_file, tmp_path, arrays):
    npz = S.save_npz(S.from_arrays(arrays), tmp_path / "ok.npz")
    for src in (lfhs_file, npz):
        blob = src.read_bytes()
        for label, data in corruptions(blob):
            path = tmp_path / f"corrupt{src.suffix}"
            if data is None:
                if src.suffix != ".lfhs":
                    continue
                with zipfile.ZipFile(src) as z, zipfile.ZipFile(path, "w") as out:
                    for n in z.namelist():
                        out.writestr(n, b"{not json" if n == "session.json" else z.read(n))
            else:
                path.write_bytes(data)
            with pytest.raises(ValidationError) as exc:
                session_io.load_any(path)
            assert exc.value.source == str(path), label


def test_missing_file_and_unknown_suffix_name_the_path(tmp_path):
    with pytest.raises(ValidationError) as exc:
        S.load(tmp_path / "nope.lfhs")
    assert field_of(exc) == "path" and "not found" in str(exc.value)
    with pytest.raises(ValidationError) as exc:
        session_io.load_any(tmp_path / "flight.csv")
    assert field_of(exc) == "path" and ".csv" in str(exc.value)


def test_validation_error_is_an_lfh_error_and_a_value_error():
    err = ValidationError("h", "bad", "f.npz")
    assert isinstance(err, LfhError) and isinstance(err, ValueError)
    assert str(err) == "f.npz: h: bad"


# ------------------------------------------------------------ TOML files


def test_annotations_toml_round_trip(tmp_path):
    ann = Annotations(np.array([3.5, 1.25, 7.0]), np.array([1.8, 0.0, 0.6]), 0.35, 2e-4)
    back = files.load_annotations(files.save_annotations(ann, tmp_path / "e.toml"))
    np.testing.assert_array_equal(back.t, [1.25, 3.5, 7.0])
    np.testing.assert_array_equal(back.rho, [0.0, 1.8, 0.6])
    assert back.length_scale == 0.35 and back.noise == 2e-4


def test_annotations_toml_defaults_and_empty_edits(tmp_path):
    p = tmp_path / "e.toml"
    p.write_text('format = "lfh-annotations"\nversion = 1\n')
    ann = files.load_annotations(p)
    assert ann.m == 0
    assert ann.length_scale == S.DEFAULT_GP_LENGTH_SCALE and ann.noise == S.DEFAULT_GP_NOISE


@pytest.mark.parametrize("text,key", [
    ('[[edit]]\nt = 1.0\n', "edit[0]"),
    ('[[edit]]\nt = 1.0\nrho = 1.0\n[[edit]]\nrho = 2.0\n', "edit[1]"),
    ('[[edit]]\nt = "soon"\nrho = 1.0\n', "edit[0]"),
    ('edit = 3\n', "edit"),
    ('[[edit]]\nt = 1.0\nrho = -0.5\n', "annot_rho"),
    ('length_scale = 0.0\n[[edit]]\nt = 1.0\nrho = 1.0\n', "gp_length_scale"),
    ('length_scale = "wide"\n', "length_scale"),
    ('noise = -1.0\n', "gp_noise"),
    ('format = "lfh-gains"\n', "format"),
    ('this is = not = toml\n', "path"),
])
def test_bad_annotations_toml_names_the_field(tmp_path, text, key):
    p = tmp_path / "e.toml"
    p.write_text(text)
    with pytest.raises(ValidationError) as exc:
        files.load_annotations(p)
    assert field_of(exc) == key
    assert exc.value.source == str(p)


def test_gains_toml_round_trip(tmp_path):
    theta = np.array([[2.4, 3.1], [0.05, 20.0], [1.0 / 3.0, 1e-3]])
    p = files.save_gains(tmp_path / "g.toml", ("person", "car", "tree"), theta,
                         variant="topk", method="bilevel", source=None)
    assert files.load_gains(p) == {"person": (2.4, 3.1), "car": (0.05, 20.0),
                                   "tree": (1.0 / 3.0, 1e-3)}
    text = p.read_text()
    assert 'variant = "topk"' in text and "source" not in text


@pytest.mark.parametrize("text,key", [
    ('format = "lfh-gains"\n', "gains"),
    ('[gains]\n', "gains"),
    ('[gains.person]\nk1 = 1.0\n', "gains.person"),
    ('[gains.person]\nk1 = 1.0\nk2 = "x"\n', "gains.person"),
    ('[gains.person]\nk1 = 0.0\nk2 = 1.0\n', "gains.person"),
    ('[gains.car]\nk1 = 1.0\nk2 = nan\n', "gains.car"),
    ('[gains]\nperson = 3\n', "gains.person"),
    ('format = "lfh-annotations"\n[gains.a]\nk1 = 1.0\nk2 = 1.0\n', "format"),
    ('[gains.a\n', "path"),
])
def test_bad_gains_toml_names_the_field(tmp_path, text, key):
    p = tmp_path / "g.toml"
    p.write_text(text)
    with pytest.raises(ValidationError) as exc:
        files.load_gains(p)
    assert field_of(exc) == key


def test_missing_toml_files_name_the_path(tmp_path):
    for loader in (files.load_gains, files.load_annotations):
        with pytest.raises(ValidationError) as exc:
            loader(tmp_path / "absent.toml")
        assert field_of(exc) == "path"


@pytest.mark.parametrize("label,entries", [
    ("json not an object", {"session.json": b"[1, 2, 3]"}),
    ("array not .npy", {"session.json": None, "t.npy": b"\x93NUMPY garbage"}),
])
def test_malformed_lfhs_members_raise_validation_error(lfhs_file, tmp_path, label, entries):
    path = tmp_path / "bad.lfhs"
    with zipfile.ZipFile(lfhs_file) as z, zipfile.ZipFile(path, "w") as out:
        for n in z.namelist():
            data = entries.get(n)
            out.writestr(n, z.read(n) if data is None else data)
    with pytest.raises(ValidationError) as exc:
        S.load(path)
    assert exc.value.source == str(path), label
