"""facefit's native .npz format: exact round trips and clear errors on bad files."""

from __future__ import annotations

import json
import zipfile
from types import MappingProxyType

import numpy as np
import pytest

import facefit
from facefit.errors import FileFormatError, InvalidInputError
from facefit.models.native import is_native, load_native, model_arrays, save_native, write_npz


def assert_same_model(back, model, dtype):
    assert type(back) is type(model) and back.kind == model.kind
    arrays, again = model_arrays(model, dtype=dtype), model_arrays(back, dtype=dtype)
    assert sorted(arrays) == sorted(again)
    for key, value in arrays.items():
        np.testing.assert_array_equal(again[key], value, err_msg=key)
    # floating-point geometry comes back as float64 holding exactly the stored values
    assert back.mean.dtype == np.float64
    np.testing.assert_array_equal(back.mean, model.mean.astype(dtype).astype(np.float64))
    assert back.metadata == model.metadata
    assert back.identity_names == model.identity_names
    assert back.expression_names == model.expression_names
    for name in ("landmarks", "regions"):
        table, other = getattr(model, name), getattr(back, name)
        assert sorted(table) == sorted(other)
        for key in table:
            np.testing.assert_array_equal(other[key], table[key])
    for what in ("identity_prior", "expression_prior"):
        for field in ("sigma", "lower", "upper"):
            np.testing.assert_array_equal(getattr(getattr(back, what), field),
                                          getattr(getattr(model, what), field))


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_round_trip_is_exact(any_model, tmp_path, dtype):
    path = tmp_path / "model.npz"
    save_native(any_model, path, dtype=dtype)
    assert is_native(path)
    back = load_native(path)
    assert_same_model(back, any_model, dtype)
    if dtype is np.float64:
        np.testing.assert_array_equal(back.instance(), any_model.instance())
    again = facefit.load_model(path)  # the registry finds native files too
    np.testing.assert_array_equal(again.instance(), back.instance())


def test_save_method_and_missing_suffix(any_model, tmp_path):
    any_model.save(tmp_path / "noext")
    assert (tmp_path / "noext.npz").is_file()
    assert_same_model(load_native(tmp_path / "noext.npz"), any_model, np.float64)


def test_native_takes_no_options(linear_model, tmp_path):
    linear_model.save(tmp_path / "m.npz")
    with pytest.raises(InvalidInputError, match=r"takes no loader options; got \['expressions'\]"):
        facefit.load_model(tmp_path / "m.npz", expressions="x.bin")


def test_truncated_file(linear_model, tmp_path):
    path = tmp_path / "m.npz"
    linear_model.save(path)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(FileFormatError, match=r"m.npz") as info:
        load_native(path)
    assert "not a readable .npz" in str(info.value)


def test_corrupted_member(linear_model, tmp_path):
    path = tmp_path / "m.npz"
    save_native(linear_model, path, compresslevel=0)
    data = bytearray(path.read_bytes())
    start = data.find(b"\x93NUMPY", data.find(b"mean.npy"))  # header of the mean array
    data[start:start + 6] = b"garbag"
    path.write_bytes(bytes(data))
    with pytest.raises(FileFormatError, match=r"m.npz"):
        load_native(path)


def test_write_npz_levels(linear_model, tmp_path):
    """Every level reads back exactly; level 6 is byte for byte numpy's savez_compressed
    (the committed default model's level), level 0 stores; a higher level is smaller."""
    arrays = model_arrays(linear_model)
    sizes = {}
    for level in (0, 1, 3, 6):
        path = tmp_path / f"l{level}.npz"
        write_npz(path, arrays, compresslevel=level)
        sizes[level] = path.stat().st_size
        with np.load(path, allow_pickle=False) as back:
            assert sorted(back.files) == sorted(arrays)
            for key, value in arrays.items():
                np.testing.assert_array_equal(back[key], value)
    np.savez_compressed(tmp_path / "numpy.npz", **arrays)
    assert (tmp_path / "l6.npz").read_bytes() == (tmp_path / "numpy.npz").read_bytes()
    assert sizes[0] > sizes[1] >= sizes[3] >= sizes[6]
    with zipfile.ZipFile(tmp_path / "l0.npz") as archive:
        assert {i.compress_type for i in archive.infolist()} == {zipfile.ZIP_STORED}


def test_foreign_npz(tmp_path):
    path = tmp_path / "foreign.npz"
    np.savez(path, something=np.zeros(3))
    with pytest.raises(FileFormatError, match=r"foreign.npz: expected a 'facefit-model' archive"):
        load_native(path)
    with pytest.raises(FileFormatError, match=r"foreign.npz: expected a facefit, ICT light or "
                                              r"FLAME .npz, found an archive holding "
                                              r"\['something'\]"):
        facefit.load_model(path)


def test_inconsistent_arrays_and_missing_keys(linear_model, tmp_path):
    arrays = model_arrays(linear_model)
    bad = dict(arrays, identity_basis=arrays["identity_basis"][:5])
    np.savez(tmp_path / "shape.npz", **bad)
    with pytest.raises(FileFormatError, match=r"shape.npz: identity basis must have shape"):
        load_native(tmp_path / "shape.npz")
    del bad["identity_basis"]
    np.savez(tmp_path / "missing.npz", **bad)
    with pytest.raises(FileFormatError, match=r"missing array 'identity_basis'"):
        load_native(tmp_path / "missing.npz")
    np.savez(tmp_path / "kind.npz", **dict(arrays, kind=np.array("tensorial")))
    with pytest.raises(FileFormatError, match=r"found 'tensorial'"):
        load_native(tmp_path / "kind.npz")
    np.savez(tmp_path / "newer.npz", **dict(arrays, format_version=np.array(99)))
    with pytest.raises(FileFormatError, match=r"format version 99 is newer"):
        load_native(tmp_path / "newer.npz")


def test_pickled_entries_are_refused(linear_model, tmp_path):
    arrays = model_arrays(linear_model)
    arrays["metadata_json"] = np.array([{"evil": 1}], dtype=object)
    np.savez(tmp_path / "obj.npz", **arrays)
    with pytest.raises(FileFormatError, match=r"obj.npz"):
        load_native(tmp_path / "obj.npz")


def test_missing_file_and_metadata_json(tmp_path):
    with pytest.raises(FileFormatError, match=r"no such file"):
        facefit.load_model(tmp_path / "nothing.npz")
    with zipfile.ZipFile(tmp_path / "z.npz", "w") as archive:
        archive.writestr("format.npy", b"not numpy")
    with pytest.raises(FileFormatError, match=r"z.npz"):
        load_native(tmp_path / "z.npz")
    assert json.loads(str(model_arrays(_tiny())["metadata_json"])) == {}


def _tiny():
    return facefit.LinearFaceModel(np.zeros((3, 3)), [[0, 1, 2]], np.zeros((3, 3, 1)),
                                   np.zeros((3, 3, 0)))


# ---------------------------------------------------- version 2: subdivided bases once
def _personalised(model, levels=1, seed=0):
    """What personalisation saves: ``model`` subdivided, with a new mean (``S + U*``) and a
    fitted identity."""
    rng = np.random.default_rng(seed)
    fine = model.subdivided(levels)
    return fine.with_mean(fine.mean + rng.normal(scale=0.5, size=fine.mean.shape),
                          identity=rng.normal(size=model.n_identity),
                          metadata={"personalized_from": "test"})


def _stored(path):
    with np.load(path, allow_pickle=False) as archive:
        return {key: archive[key] for key in archive.files}


@pytest.mark.parametrize("levels", [1, 2])
def test_subdivided_bases_are_stored_once_and_rebuilt_exactly(any_model, tmp_path, levels):
    person = _personalised(any_model, levels)
    path = tmp_path / "person.npz"
    save_native(person, path)
    stored = _stored(path)
    assert int(stored["format_version"]) == 2 and int(stored["basis_levels"]) == levels
    np.testing.assert_array_equal(stored["basis_faces"], any_model.faces)
    for key, value in stored.items():
        if key in ("identity_basis", "expression_basis", "core"):
            assert len(value) == any_model.n_vertices  # the coarse rows only
    back = load_native(path)
    assert_same_model(back, person, np.float64)
    rng = np.random.default_rng(1)
    theta, psi = rng.normal(size=person.n_identity), rng.uniform(size=person.n_expression)
    # the same sparse products as subdivided(): bit for bit in float64
    np.testing.assert_array_equal(back.instance(theta, psi), person.instance(theta, psi))
    np.testing.assert_array_equal(back.identity_jacobian(theta, psi),
                                  person.identity_jacobian(theta, psi))
    np.testing.assert_array_equal(back.expression_jacobian(theta, psi),
                                  person.expression_jacobian(theta, psi))
    np.testing.assert_array_equal(back.subdivided().instance(theta, psi),
                                  person.subdivided().instance(theta, psi))
    # and it is the dense (version 1) file's model
    save_native(person, tmp_path / "dense.npz", compact=False)
    assert int(_stored(tmp_path / "dense.npz")["format_version"]) == 1
    dense = facefit.load_model(tmp_path / "dense.npz")
    assert_same_model(dense, back, np.float64)


def test_personalised_default_model_file_is_small_and_exact(tmp_path):
    """The default model personalised (17k vertices) in float32, as ``facefit personalize``
    writes it: 6.7 MB instead of 28 MB, and the model that comes back equals the one in
    memory to float32 rounding of the mean (< 1e-5 mm for a head within ±256 mm)."""
    from facefit.output.personalization import save_native as written_by_personalize

    assert written_by_personalize is save_native
    person = _personalised(facefit.load_model("default"))
    save_native(person, tmp_path / "person.npz", dtype=np.float32)
    save_native(person, tmp_path / "dense.npz", dtype=np.float32, compact=False)
    size, dense_size = ((tmp_path / name).stat().st_size / 2**20
                        for name in ("person.npz", "dense.npz"))
    assert size <= 8.0 and dense_size > 3 * size
    back, dense = facefit.load_model(tmp_path / "person.npz"), load_native(tmp_path / "dense.npz")
    # the default model's bases are float32 values: the coarse ones are stored exactly, so
    # the rebuilt fine ones are the in-memory ones exactly
    np.testing.assert_array_equal(back.identity_basis, person.identity_basis)
    np.testing.assert_array_equal(back.expression_basis, person.expression_basis)
    rng = np.random.default_rng(2)
    for theta, psi in ((None, None), (rng.normal(size=person.n_identity),
                                      rng.uniform(size=person.n_expression))):
        exact = person.instance(theta, psi)
        assert np.abs(back.instance(theta, psi) - exact).max() < 1e-5
        # the dense float32 file rounds every fine basis entry: no more exact than this one
        assert np.abs(dense.instance(theta, psi) - exact).max() < 1e-4
    assert back.landmarks.keys() == person.landmarks.keys()
    for name in person.regions:
        np.testing.assert_array_equal(back.regions[name], person.regions[name])


def _with_fine_expressions(person, rows, seed=3):
    """``person`` whose expression unit 0 differs from the interpolation at ``rows`` (new
    vertices of the fine mesh), as a personalised model's own expression shapes do."""
    basis = person.expression_basis.copy()
    basis[rows, :, 0] += np.random.default_rng(seed).normal(scale=0.3, size=(len(rows), 3))
    return person.with_expression_basis(basis)


def test_sparse_fine_detail_is_stored_beside_the_coarse_bases(linear_model, tmp_path):
    person = _personalised(linear_model)
    new = np.arange(linear_model.n_vertices, person.n_vertices)
    fine = _with_fine_expressions(person, new[:3])
    save_native(fine, tmp_path / "person.npz")
    stored = _stored(tmp_path / "person.npz")
    assert int(stored["format_version"]) == 2 and int(stored["basis_levels"]) == 1
    assert len(stored["expression_basis"]) == linear_model.n_vertices
    np.testing.assert_array_equal(stored["detail/expression_basis/rows"], new[:3])
    np.testing.assert_array_equal(stored["detail/expression_basis/columns"], [0, 0, 0])
    assert not any(key.startswith("detail/identity_basis") for key in stored)
    back = load_native(tmp_path / "person.npz")
    np.testing.assert_allclose(back.expression_basis, fine.expression_basis, atol=1e-12)
    np.testing.assert_array_equal(back.identity_basis, fine.identity_basis)
    # the detail's own precision can be lower than the file's
    save_native(fine, tmp_path / "half.npz", dtype=np.float32, detail_dtype=np.float16)
    assert _stored(tmp_path / "half.npz")["detail/expression_basis/values"].dtype == np.float16
    half = load_native(tmp_path / "half.npz")
    np.testing.assert_allclose(half.expression_basis, fine.expression_basis, atol=2e-3)


def test_bases_that_are_not_midpoint_averages_stay_dense(linear_model, tmp_path):
    # every new vertex off its edge ends' average: detail would outweigh dense storage
    person = _personalised(linear_model)
    new = np.arange(linear_model.n_vertices, person.n_vertices)
    bumped = person.identity_basis.copy()
    bumped[new] += 1e-3
    odd = facefit.LinearFaceModel(person.mean, person.faces, bumped, person.expression_basis,
                                  identity_names=person.identity_names,
                                  expression_names=person.expression_names)
    save_native(odd, tmp_path / "odd.npz")
    stored = _stored(tmp_path / "odd.npz")
    assert int(stored["format_version"]) == 1 and "basis_levels" not in stored
    np.testing.assert_array_equal(load_native(tmp_path / "odd.npz").identity_basis, bumped)
    # detail only on the finest level: a model subdivided twice whose level-1 vertices
    # differ is stored on its level-1 mesh (their difference reaches the finest level's
    # interpolation as detail), and comes back as it was
    twice = _personalised(linear_model, levels=2)
    middle = np.arange(linear_model.n_vertices, person.n_vertices)   # level-1 vertices
    changed = _with_fine_expressions(twice, middle[:2])
    save_native(changed, tmp_path / "twice.npz")
    stored = _stored(tmp_path / "twice.npz")
    assert int(stored["basis_levels"]) == 1 and len(stored["expression_basis"]) == len(
        person.mean)
    np.testing.assert_allclose(load_native(tmp_path / "twice.npz").expression_basis,
                               changed.expression_basis, atol=1e-12)


@pytest.mark.parametrize(("change", "message"), [
    ({"detail/expression_basis/rows": np.array([0, 1, 10**6])},
     r"'?detail/expression_basis/rows'?: expected ids below \d+"),
    ({"detail/expression_basis/columns": np.array([0, 0])},
     r"detail/expression_basis/values: expected \(3, 3\) beside 3 rows and 2 columns"),
    ({"detail/expression_basis/values": np.full((3, 3), np.nan)}, r"holds NaN or inf"),
    ({"detail/mean/rows": np.array([0])}, r"'detail/mean/...': detail of no subdivided basis"),
])
def test_bad_detail_entries_name_the_file_and_the_entry(linear_model, tmp_path, change,
                                                        message):
    person = _personalised(linear_model)
    new = np.arange(linear_model.n_vertices, person.n_vertices)
    arrays = model_arrays(_with_fine_expressions(person, new[:3]))
    np.savez(tmp_path / "bad.npz", **dict(arrays, **change))
    with pytest.raises(FileFormatError, match=r"bad.npz: .*" + message):
        load_native(tmp_path / "bad.npz")


@pytest.mark.parametrize(("change", "message"), [
    ({"basis_levels": np.array(7)}, r"'basis_levels': expected an integer in 1\.\.5"),
    ({"basis_levels": np.array(2)}, r"subdivided 2 times give"),
    ({"basis_faces": np.array([[0, 1, 99]])}, r"'basis_faces': expected \(F, 3\) vertex ids"),
    ({"basis_faces": "reversed"}, r"does not give the model's triangles"),
])
def test_inconsistent_subdivided_bases_name_the_file(linear_model, tmp_path, change, message):
    arrays = model_arrays(_personalised(linear_model))
    assert int(arrays["basis_levels"]) == 1
    if isinstance(change.get("basis_faces"), str):
        change = {"basis_faces": arrays["basis_faces"][:, ::-1].copy()}
    np.savez(tmp_path / "bad.npz", **dict(arrays, **change))
    with pytest.raises(FileFormatError, match=r"bad.npz: .*" + message):
        load_native(tmp_path / "bad.npz")


# ------------------------------------------------- model classes: stored by their kind tag
class _Scaled(facefit.LinearFaceModel):
    """A subclass without a tag of its own: stored and read back as its parent's kind."""


def test_subclass_without_its_own_kind_is_stored_as_its_parent(linear_model, tmp_path):
    scaled = _Scaled(linear_model.mean, linear_model.faces, linear_model.identity_basis,
                     linear_model.expression_basis,
                     expression_names=linear_model.expression_names)
    save_native(scaled, tmp_path / "scaled.npz")
    back = load_native(tmp_path / "scaled.npz")
    assert type(back) is facefit.LinearFaceModel and back.kind == "linear"
    np.testing.assert_array_equal(back.instance(), scaled.instance())


def test_a_new_model_class_is_saved_and_loaded_by_its_kind(monkeypatch, linear_model, tmp_path):
    """The format names no model class: a subclass with its own ``kind`` and basis arrays
    round-trips, bit for bit, with nothing added to :mod:`facefit.models.native`."""
    from facefit.models import native

    monkeypatch.setattr(native, "_MODEL_CLASSES", dict(native._MODEL_CLASSES))

    class Shifted(facefit.LinearFaceModel):  # one more per-vertex array, (N, 3)
        kind = "shifted"
        basis_ndims = MappingProxyType({**facefit.LinearFaceModel.basis_ndims, "shift": 2})

        def __init__(self, mean, faces, identity_basis, expression_basis, shift, **kwargs):
            super().__init__(mean, faces, identity_basis, expression_basis, **kwargs)
            self.shift = np.asarray(shift, dtype=np.float64)

        def instance(self, identity=None, expression=None):
            return super().instance(identity, expression) + self.shift

        def basis_arrays(self):
            return {**super().basis_arrays(), "shift": self.shift}

        @classmethod
        def from_basis_arrays(cls, mean, faces, bases, **kwargs):
            return cls(mean, faces, bases["identity_basis"], bases["expression_basis"],
                       bases["shift"], **kwargs)

    shift = np.random.default_rng(3).normal(size=linear_model.mean.shape)
    model = Shifted(linear_model.mean, linear_model.faces, linear_model.identity_basis,
                    linear_model.expression_basis, shift,
                    expression_names=linear_model.expression_names,
                    identity=linear_model.identity, landmarks=linear_model.landmarks,
                    regions=linear_model.regions)
    assert model.has_constant_jacobians  # inherited from the linear model
    for person, name in ((model, "plain"), (_personalised(model), "person")):
        save_native(person, tmp_path / f"{name}.npz")
        back = load_native(tmp_path / f"{name}.npz")
        assert type(back) is Shifted
        assert_same_model(back, person, np.float64)
        np.testing.assert_array_equal(back.instance(), person.instance())
    assert int(_stored(tmp_path / "person.npz")["basis_levels"]) == 1  # shift stored coarse
    with pytest.raises(TypeError, match=r"model kind 'shifted' is taken by"):
        type("Other", (facefit.LinearFaceModel,), {"kind": "shifted"})
    np.savez(tmp_path / "kind.npz", **dict(model_arrays(model), kind=np.array("tensorial")))
    with pytest.raises(FileFormatError, match=r"expected kind 'linear' or 'multilinear' or "
                                              r"'shifted', found 'tensorial'"):
        load_native(tmp_path / "kind.npz")
