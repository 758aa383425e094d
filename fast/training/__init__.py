"""What ``python -m fast.train`` (`fast/train.py`, the loop) is built from, as library modules others import.

==============  ==================================================================================
module          what
==============  ==================================================================================
`config`        `TrainConfig` (every option, FlowNet3D's recipe by default), the presets (`QUICK`:
                the no-argument run), the learning-rate and BatchNorm schedules
`batches`       the data folder, the training and held-out sets, each epoch's batches
`model`         the network at its initial weights, its optimiser and schedule (`build_model`)
`objective`     the loss of ``--loss`` and its terms (`loss_terms`)
`distributed`   this process's place in a torchrun run (`init_distributed`), threads, what the
                processes share
`rng`           seeding, and the random states a checkpoint saves and a resumed run restores
`allocator`     glibc's allocator setting for CPU runs (`keep_freed_memory`)
`runs`          the run folder and its lock, the checkpoint record, resuming from it
`log`           what a run writes: ``config.json``, ``metrics.csv``, TensorBoard, checkpoints, lines
==============  ==================================================================================
"""
