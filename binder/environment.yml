# The Binder (repo2docker) environment: environment.yml without the package itself, which
# binder/postBuild installs once the repository is in the image (so repo2docker can build and
# cache this environment before it copies the repository in). tests/test_packaging.py keeps
# the two equal.
# On mybinder.org: the repository's URL, and lab/tree/notebooks/00_the_jiggling_body_dataset.ipynb
# as the path to open.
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
