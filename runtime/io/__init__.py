"""Files: SemanticKITTI scans, labels and sequence folders (``kitti``), calibration and poses
(``poses``), SSC volumes and voxel files (``ssc``), PLY (``ply``), NPZ (``npz``), the class maps
(``classes``), atomic writes (``files``) and disk-full errors (``disk``). Every writer is atomic
and every reader names the file and the fix when it refuses one."""
