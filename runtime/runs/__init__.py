"""Completing many scans: finding and reading them (``scans``), the resumable, fault-tolerant
run over one file, a folder or a dataset (``dataset``), its journal (``journal``) and the one
writer lock it holds (``lock``), and the scale-out on Ray (``ray_cluster``, the optional
``cluster`` extra; never imported by the base runtime)."""
