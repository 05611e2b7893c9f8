"""What a process keeps on disk and where: the run directory (:mod:`.rundir`) and each
process's one journal (:mod:`.journal`)."""
