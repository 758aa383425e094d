"""``python -m fast.data ROOT``: check a folder of FlowNet3D ``.npz`` files and fill the normals cache."""
import sys

from .datasets import main

sys.exit(main())
