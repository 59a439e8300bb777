"""Scores and the references they need: the SSC metrics of semantic-kitti-api and Chamfer
distance (``metrics``), ``diffssc evaluate`` (``evaluate``), the segmenter scored point by point
(``segmenter``), ground truth aggregated from labelled sweeps (``groundtruth``), and the
statistics that compare a synthetic world with real scans (``scan_statistics``,
``data_compare``)."""
