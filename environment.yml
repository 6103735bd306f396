# Conda environment for nmsm (same packages as pyproject.toml; OpenSim from the OpenSim conda
# channel, which also has macOS builds; CasADi from pip).
# conda env create -f environment.yml && conda activate nmsm && nmsm book
name: nmsm
channels:
  - opensim-org
  - conda-forge
dependencies:
  - python>=3.11,<3.13
  - numpy>=1.26
  - scipy>=1.11
  - pandas>=2.1
  - matplotlib>=3.8
  - ipywidgets>=8.0
  - tqdm>=4.66
  - distributed>=2024.1
  - jupyterlab>=4.0
  - opensim-org::opensim>=4.6
  - pip
  - pip:
      - casadi>=3.8
      - ezc3d>=1.5
      - viser>=1.1,<1.2
      - jupyter-book>=1.0,<2
      - ipykernel>=6.25
      - nbclient>=0.9
      - jupyter-server-mathjax>=0.2.6
      - pytest>=8.0
      - pytest-xdist>=3.5
      - nbmake>=1.5
      - statsmodels>=0.14
      - hypothesis>=6.90
      - -e .
