"""Training and evaluation data, numpy-only: the KITTI object-layout reader and the LiDAR simulator."""
