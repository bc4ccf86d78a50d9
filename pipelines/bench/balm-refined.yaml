# BALM with odometry sigmas that say what its poses are: the sessions' poses are the sequence's
# own refined trajectory (../shared/data/README.md), so each edge gets 1 mm and 0.01 deg instead
# of the defaults for ordinary odometry (5 cm, 0.5 deg); values taken from that description,
# not tuned (`tools/bench.py run balm-refined`).
merge:
  ingest:
    sigma_translation: 0.001
    sigma_rotation_deg: 0.01
