# conda-forge environment for minimal-autoavatar; mirrors pyproject.toml's runtime,
# dev and lab dependencies (tests/test_packaging.py fails when the two drift apart).
#   conda env create -f environment.yml && conda activate minimal-autoavatar
name: minimal-autoavatar
channels:
  - conda-forge
dependencies:
  - python>=3.11
  - pip
  # runtime
  - pytorch>=2.2
  - numpy>=1.24
  - scipy>=1.10
  - trimesh>=4.0
  - embreex>=2.17
  - rtree>=1.0
  - pyvista>=0.43
  - vtk>=9.4
  - scikit-image>=0.21
  - matplotlib>=3.7
  - imageio>=2.31
  - pillow>=10.0
  - tqdm>=4.65
  - nbformat>=5.9
  # dev
  - pytest>=7.4
  - pytest-xdist>=3.5
  - nbval>=0.11
  - nbclient>=0.9
  - ipykernel>=6.25
  - ruff>=0.5
  # lab
  - jupyterlab>=4.0
  - ipywidgets>=8.0
  - anywidget>=0.9
  - trame-pyvista>=0.3.6
  - jupyter-server-proxy>=4.0
  - nest-asyncio2>=1.7
  - pip:
      - --no-deps -e .
