"""The torch-free file contract: the only project code that both `train/` and `viewer/` import.

    errors       UserError, exit codes, atomic writes, output folders, the CLI entry wrapper
    cli          the one-line argument parser and its argument types
    conventions  pixel centres, file <-> internal intrinsics, rescaling K, GL <-> CV axes,
                 LAST_DELTA, the scene radius, PSNR
    posefile     the course-format .npz: one reader, one writer
    metadata     the ONNX model's metadata: format version, kinds, graph names, keys; build, decode
    occupancy    the occupancy bitfield: pack, unpack, look up
    atlas        the fast field's atlas layout (tiles, shapes), what loading one costs
    runtime      open_model: the onnxruntime session, providers, int8

Nothing here imports torch, train/ or viewer/ (numpy and the standard library; onnxruntime only
inside `runtime`, on first use).
"""
