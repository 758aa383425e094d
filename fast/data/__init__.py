"""Data: what reads, writes and generates the inputs of `fast`'s computations (no computation of its own).

==================  ===========================================================================
module              what
==================  ===========================================================================
`datasets`          FlowNet3D's processed FlyingThings3D and KITTI ``.npz`` files as torch Datasets,
                    with the frame-2 normals cache (``python -m fast.data ROOT`` checks a folder)
`hplflownet`        HPLFlowNet's layout (a folder per pair, ``pc1.npy`` / ``pc2.npy``), FlyingThings3D
                    subset and KITTI, with its depth cut and ground removal
`formats`           which of these reads a folder (``detect_format``, ``open_dataset``)
`synthetic`         the procedural FlyingThings3D-format set (``python -m fast.data.synthetic OUT``)
`prepare_kitti`     KITTI Scene Flow 2015 to FlowNet3D's KITTI ``.npz``
                    (``python -m fast.data.prepare_kitti RAW OUT``)
`prepare_ft3d`      FlyingThings3D's PFM ground truth to FlowNet3D's ``.npz``, FlowNet3D's procedure
                    (``python -m fast.data.prepare_ft3d RAW OUT``)
`frames`            depth-frame folders, the input of ``python -m fast.reconstruct``
`sequences`         generated deforming sequences in that format (``python -m fast.data.sequences OUT``)
`io`                single files: 16-bit depth PNGs, masks, intrinsics, poses
==================  ===========================================================================
"""
from .datasets import KITTI, FlyingThings3D, load_pair

__all__ = ["FlyingThings3D", "KITTI", "load_pair"]
