"""clic_vacc: a virtual CLIC main linac (physics, corrections, studies; no ROS import)."""

# Kept equal to setup.py and package.xml (test/test_study.py checks); a study's
# resume key and every result record carry it.
__version__ = "0.1.0"
