"""Jobs parse strictly; part symmetry groups are right for the shapes the cell handles."""
from __future__ import annotations

import numpy as np
import pytest
import trimesh

from m2s_ros.core.assembly.job import Job
from m2s_ros.core.assembly.symmetry import mesh_symmetries
from m2s_ros.core.geometry import transform_points


def test_shipped_jobs_load():
    job = Job.load("stool")
    assert job.item == "generated:demo_stool" and job.pose_source == "model" and job.planner == "annotated"
    assert Job.load("stool_gt").pose_source == "ground_truth"


@pytest.mark.parametrize("field,value,msg", [("planner", "gpt5", "planner 'gpt5'"),
                                             ("pose_source", "guess", "pose_source 'guess'"),
                                             ("perception", "eyes", "perception 'eyes'")])
def test_bad_job_values_are_refused_with_the_field(field, value, msg):
    with pytest.raises(ValueError, match=msg):
        Job.from_dict({"name": "j", "item": "x", field: value})


def test_job_needs_name_and_item(tmp_path):
    with pytest.raises(ValueError, match="needs 'name' and 'item'"):
        Job.from_dict({"item": "x"})
    bad = tmp_path / "j.yaml"
    bad.write_text("foo: 1\n")
    with pytest.raises(ValueError, match="no 'job' mapping"):
        Job.load(bad)
    with pytest.raises(FileNotFoundError):
        Job.load(tmp_path / "absent.yaml")


@pytest.mark.parametrize("dims,expected", [((0.035, 0.035, 0.43), 8), ((0.3, 0.2, 0.022), 4)])
def test_box_symmetries(dims, expected):
    mesh = trimesh.creation.box(dims)
    mesh.apply_translation((0.1, -0.2, 0.3))  # mesh frame not at the centroid, as in assembled items
    syms = mesh_symmetries([mesh])
    assert len(syms) == expected
    assert np.allclose(syms[0], np.eye(4), atol=1e-6)
    for S in syms:  # each maps the shape onto itself
        moved = transform_points(S, mesh.vertices)
        d = np.min(np.linalg.norm(moved[:, None] - mesh.vertices[None], axis=2), axis=1)
        assert d.max() < 1e-6  # exact: vertices land on vertices


@pytest.mark.parametrize("seed", [48, 56, 100, 109])
def test_a_square_stick_has_only_its_eight_symmetries_whatever_the_sampling(seed):
    # these sampling seeds let a flip about an axis 30 deg off the stick's faces through (it turns the stick
    # 60 deg, yet moves its samples only a few mm): the job of layout 100 pressed a leg in 31 deg askew with it
    mesh = trimesh.creation.box((0.035, 0.035, 0.428))
    mesh.apply_translation((0.1275, 0.1275, 0.214))
    syms = mesh_symmetries([mesh], seed=seed)
    assert len(syms) == 8
    for S in syms:
        moved = transform_points(S, mesh.vertices)
        d = np.min(np.linalg.norm(moved[:, None] - mesh.vertices[None], axis=2), axis=1)
        assert d.max() < 1e-6


def test_asymmetric_body_has_only_identity():
    a = trimesh.creation.box((0.3, 0.2, 0.1))
    b = trimesh.creation.box((0.05, 0.05, 0.2))
    b.apply_translation((0.1, 0.05, 0.15))
    assert len(mesh_symmetries([a, b])) == 1
