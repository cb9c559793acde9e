from setuptools import find_packages, setup

with open("README.md", encoding="utf-8") as f:
    long_description = f.read()

setup(
    name="rllib-depo",
    version="0.1.0",
    description=(
        "DEPO (Diversity-regularized Ensemble Policy Optimization) as a Ray RLlib algorithm"
    ),
    long_description=long_description,
    long_description_content_type="text/markdown",
    packages=find_packages(include=["rllib_depo", "rllib_depo.*"]),
    python_requires=">=3.9",
    install_requires=[
        "ray[rllib,tune]==2.61.*",
        # Install torch before this package (see README): an open-ended torch
        # requirement with no torch present pulls a multi-GB CUDA build.
        "torch>=2.1",
        "gymnasium[mujoco]",
        "numpy",
        "pyyaml",
        "matplotlib",  # `rllib-depo plot`; brings Pillow for `rllib-depo evaluate --video x.gif`
    ],
    extras_require={
        "test": ["pytest>=7", "pytest-timeout", "onnx", "onnxruntime", "ruff"],
        "video": ["imageio", "imageio-ffmpeg"],  # `--video x.mp4`
        "export": ["onnx", "onnxruntime"],  # `rllib-depo export CKPT -o policy.onnx`
    },
    entry_points={
        "console_scripts": [
            "rllib-depo=rllib_depo.tools.cli:main",
            "rllib=rllib_depo.tools.cli:rllib_main",  # RLlib removed its own `rllib` command
        ]
    },
    classifiers=[
        "Programming Language :: Python :: 3",
        "Topic :: Scientific/Engineering :: Artificial Intelligence",
    ],
)
