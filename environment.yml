# Conda environment for learners on macOS, Windows (WSL2 recommended) or any Linux with conda:
#   conda env create -f environment.yml && conda activate so100-course
# The pip pins repeat pyproject.toml's (a test keeps them identical); the last lines install the
# course library and its LeRobot plugins, in editable mode, from this checkout.
name: so100-course
channels:
  - conda-forge
dependencies:
  - python=3.12
  - ffmpeg
  - pip
  - pip:
      - lerobot[dataset,training,feetech,smolvla,peft,async,diffusion,viz]==0.6.1
      - torch==2.11.0
      - torchvision==0.26.0
      - transformers==5.5.4
      - peft==0.22.0
      - timm==1.0.31
      - accelerate==1.16.0
      - bitsandbytes==0.50.2
      - mujoco==4.0.1
      - lerobot-doctor==0.2.0
      - gymnasium==1.4.0
      - numpy==2.2.6
      - matplotlib==3.11.2
      - mediapy==1.2.7
      - h5py==3.16.0
      - tensorboard==2.22.0
      - tqdm==4.70.1
      - packaging==25.0
      - jupyterlab==4.6.7
      - ipykernel==7.4.0
      - nbconvert==7.18.0
      - ipywidgets==8.1.9
      - nbmake==1.5.5
      - pytest==9.2.0
      - hypothesis==6.173.3
      - -e .
      - -e plugins/lerobot_robot_so100_sim
      - -e plugins/lerobot_policy_course_vla
