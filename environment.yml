# conda-forge environment for bnsae. The pip section mirrors pyproject.toml
# (tests/test_packaging.py keeps the two in step) and installs the project.
# Usage: conda env create -f environment.yml && conda activate bnsae
name: bnsae
channels:
  - conda-forge
dependencies:
  - python=3.11
  - pip
  - libusb            # open3d's wheels need libusb-1.0.so.0
  - pip:
      - -c constraints.txt
      - numpy>=1.24
      - scipy>=1.10
      - pandas>=2.0
      - matplotlib>=3.7
      - seaborn>=0.12
      - torch>=2.1
      - scikit-learn>=1.3
      - shapely>=2.0
      - tifffile>=2023.1
      - Pillow>=9.5
      - opencv-python-headless>=4.8
      - tqdm>=4.65
      - ipywidgets>=8.0
      - jupyterlab>=4.0
      - ipykernel>=6.0
      - nbformat>=5.9
      - nbclient>=0.8
      - open3d-cpu>=0.18; sys_platform == 'linux' and platform_machine == 'x86_64'
      - open3d>=0.18; sys_platform != 'linux' or platform_machine != 'x86_64'
      - pytest>=7,<10
      - nbmake>=1.5
      - pytest-xdist>=3.3
      - -e .[dev]
