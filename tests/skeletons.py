"""Hand-built skeletons for unit tests that must not depend on the template parser.

``full_body()`` is a 15-segment, 41-marker human, Z up, x forward, y left, standing at the zero
joint state with the pelvis root at the Free joint's translation; ``chain(joint)`` is a
three-segment chain for checking one joint type.
"""

from __future__ import annotations

import numpy as np

from vststream.kinematics import JointType, Skeleton, SkeletonBuilder

BALL_COV = np.diag([0.5, 0.5, 0.5]) ** 2 * 4


def full_body(name: str = "Body") -> Skeleton:
    b = SkeletonBuilder(name)
    b.add_segment("Pelvis", None, JointType.FREE, mean=[0, 0, 0, 0, 0, 950.0])
    b.add_segment("Thorax", "Pelvis", JointType.BALL, pre_position=[0, 0, 110], covariance=np.diag([0.3, 0.3, 0.3]) ** 2)
    b.add_segment("Head", "Thorax", JointType.BALL, pre_position=[0, 0, 500], covariance=np.diag([0.5, 0.5, 0.5]) ** 2)
    for side, sgn in (("L", 1.0), ("R", -1.0)):
        b.add_segment(f"{side}Humerus", "Thorax", JointType.BALL, pre_position=[0, sgn * 180, 430], covariance=BALL_COV)
        b.add_segment(f"{side}Radius", f"{side}Humerus", JointType.HINGE, pre_position=[0, 0, -290], axis=[0, 1, 0],
                      covariance=[[1.0]])
        b.add_segment(f"{side}Hand", f"{side}Radius", JointType.HARDYSPICER, pre_position=[0, 0, -260],
                      axis_pair=[0, 1, 0, 1, 0, 0], covariance=np.diag([0.5, 0.5]) ** 2)
        b.add_segment(f"{side}Femur", "Pelvis", JointType.BALL, pre_position=[0, sgn * 90, -70], covariance=BALL_COV)
        b.add_segment(f"{side}Tibia", f"{side}Femur", JointType.HINGE, pre_position=[0, 0, -400], axis=[0, 1, 0],
                      covariance=[[1.0]])
        b.add_segment(f"{side}Foot", f"{side}Tibia", JointType.HARDYSPICER, pre_position=[0, 0, -400],
                      axis_pair=[0, 1, 0, 1, 0, 0], covariance=np.diag([0.4, 0.3]) ** 2)
    for m, p in {"LASI": (60, 120, 30), "RASI": (60, -120, 30), "LPSI": (-90, 50, 40), "RPSI": (-90, -50, 40)}.items():
        b.add_marker(m, "Pelvis", p)
    for m, p in {"C7": (-80, 0, 450), "T10": (-110, 0, 200), "CLAV": (40, 0, 400), "STRN": (90, 0, 250),
                 "RBAK": (-100, -80, 330)}.items():
        b.add_marker(m, "Thorax", p)
    for m, p in {"LFHD": (90, 60, 80), "RFHD": (90, -60, 80), "LBHD": (-80, 60, 90), "RBHD": (-80, -60, 90)}.items():
        b.add_marker(m, "Head", p)
    for side, sgn in (("L", 1.0), ("R", -1.0)):
        b.add_marker(f"{side}SHO", f"{side}Humerus", (0, sgn * 20, 60))
        b.add_marker(f"{side}UPA", f"{side}Humerus", (-40, sgn * 45, -150))
        b.add_marker(f"{side}ELB", f"{side}Humerus", (-20, sgn * 40, -285))
        b.add_marker(f"{side}FRA", f"{side}Radius", (-30, sgn * 40, -120))
        b.add_marker(f"{side}WRA", f"{side}Radius", (0, sgn * 35, -250))
        b.add_marker(f"{side}WRB", f"{side}Radius", (0, -sgn * 25, -250))
        b.add_marker(f"{side}FIN", f"{side}Hand", (20, 0, -80))
        b.add_marker(f"{side}THI", f"{side}Femur", (10, sgn * 70, -200))
        b.add_marker(f"{side}KNE", f"{side}Femur", (0, sgn * 55, -395))
        b.add_marker(f"{side}TIB", f"{side}Tibia", (20, sgn * 55, -200))
        b.add_marker(f"{side}ANK", f"{side}Tibia", (0, sgn * 45, -395))
        b.add_marker(f"{side}HEE", f"{side}Foot", (-60, 0, -45))
        b.add_marker(f"{side}TOE", f"{side}Foot", (140, 0, -55))
        b.add_marker(f"{side}MT5", f"{side}Foot", (100, sgn * 40, -55))
    for a, c in (("LASI", "RASI"), ("RASI", "RPSI"), ("RPSI", "LPSI"), ("LPSI", "LASI"), ("C7", "CLAV"),
                 ("LFHD", "RFHD"), ("LKNE", "LANK"), ("RKNE", "RANK"), ("LHEE", "LTOE"), ("RHEE", "RTOE")):
        b.add_stick(a, c)
    return b.build()


def chain(joint: JointType) -> Skeleton:
    """Root (Free) -> A (joint) -> B (joint), 100 mm apart along x, one marker per segment end."""
    b = SkeletonBuilder("Chain")
    b.add_segment("Root", None, JointType.FREE)
    b.add_segment("A", "Root", joint, pre_position=[100, 0, 0], axis=[0, 0, 1], axis_pair=[0, 0, 1, 0, 1, 0])
    b.add_segment("B", "A", joint, pre_position=[100, 0, 0], axis=[0, 0, 1], axis_pair=[0, 0, 1, 0, 1, 0])
    b.add_marker("R1", "Root", (0, 10, 0))
    b.add_marker("A1", "A", (50, 0, 0))
    b.add_marker("B1", "B", (50, 0, 0))
    return b.build()
