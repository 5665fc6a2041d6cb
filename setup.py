"""m2s_ros: ament_python-style package; `pip install -e .` or colcon both work."""
from glob import glob

from setuptools import find_packages, setup

PACKAGE = "m2s_ros"

NODES = [
    "cell_sim",
    "arm_driver",
    "scene_perception",
    "manual_planner",
    "pose_estimator",
    "motion_planner",
    "assembly_executive",
]

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(exclude=["test"]),
    include_package_data=True,
    package_data={PACKAGE: ["prompts/*.txt", "assets/*", "assets/**/*"]},
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        (f"share/{PACKAGE}/msg_schemas", glob("msg_schemas/*.json")),
        (f"share/{PACKAGE}/config", glob("config/*.yaml")),
        (f"share/{PACKAGE}/config/jobs", glob("config/jobs/*.yaml")),
    ],
    zip_safe=True,
    maintainer="m2s_ros developers",
    maintainer_email="dev@m2s-ros.invalid",
    description="Dual-arm furniture-assembly cell driven by an assembly manual (Manual2Skill on ROS 2).",
    license="Apache-2.0",
    python_requires=">=3.10",
    entry_points={
        "console_scripts": [f"{n} = {PACKAGE}.nodes.{n}:main" for n in NODES]
        + [
            "m2s-cell = m2s_ros.cli.cell:main",
            "m2s = m2s_ros.cli.ros_tool:main",
            "m2s-eval = m2s_ros.cli.eval:main",
            "m2s-bench = m2s_ros.cli.bench:main",
            "m2s-train = m2s_ros.core.model.train:main",
            "m2s-dataset = m2s_ros.core.furniture.dataset_cli:main",
        ],
    },
)
