# Environment for the REAL OpenVLA-7B (course_lib/vla/hub.py; notebook 04b, section 8) with the library
# versions OpenVLA's authors used. Why a second environment: OpenVLA's remote code (trust_remote_code=True)
# was written for transformers 4.40.1; with transformers >= 4.50 it breaks, and once patched generate()
# ignores the image (openvla/openvla#346). LeRobot 0.6.1 needs transformers >= 5.4, so no environment has both.
#
# What runs where:
#   environment.yml (so100-course): every notebook top to bottom, 04b included; with USE_OPENVLA=True its
#       section-8 cell stops at the transformers guard, before any download.
#   this file (openvla): only the 7B path, course_lib.vla.hub, which imports numpy and, when called, torch,
#       transformers and PIL; no LeRobot, MuJoCo or simulator. Python 3.12, as pyproject.toml requires, so the
#       course installs here too, without its dependencies (they would pull transformers 5):
#   conda env create -f environment-openvla.yml && conda activate openvla && pip install --no-deps -e .
#   python -c "import numpy as np; from PIL import Image; from course_lib.vla import hub
#   model, processor = hub.load_openvla(bits=4)
#   print(hub.predict_action_openvla(model, processor, np.asarray(Image.open('frame.png').convert('RGB')),
#                                    'pick the red cube and place it in the bin', unnorm_key='bridge_orig'))"
#
# NOT RUN BY THE COURSE: its machines have no GPU and no hub; versions come from OpenVLA's README/pyproject,
# moved to the nearest releases with Python 3.12 wheels (torch 2.2 is the first with them; sentencepiece 0.2.0).
# Needs a CUDA GPU (~8 GB for 4-bit inference, ~16 GB bf16; fine-tuning with LoRA: 24-48 GB) and internet.
# Optional, for faster training (needs a CUDA toolchain): pip install "flash-attn==2.5.5" --no-build-isolation
name: openvla
channels:
  - pytorch
  - nvidia
  - conda-forge
dependencies:
  - python=3.12
  - pip
  - pip:
      - torch==2.2.0
      - torchvision==0.17.0
      - transformers==4.40.1
      - tokenizers==0.19.1
      - timm==0.9.10
      - peft==0.11.1
      - bitsandbytes==0.43.0
      - accelerate>=0.25.0
      - draccus==0.8.0
      - sentencepiece==0.2.0
      - numpy<2
      - pillow
