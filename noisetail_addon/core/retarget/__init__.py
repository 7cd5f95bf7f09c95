"""Retargeting a solve (the 24-joint SMPL-topology skeleton) onto the user's own rig; bpy-free.

- ``mapping``: which rig bone plays each SMPL joint (presets as JSON in ``assets/retarget/``,
  automatic detection from names and hierarchy, ``MappingError`` naming what is missing);
- ``rig``: the rig at rest as core sees it (``RigRest``, filled by ``blender/retarget.py``);
- ``transfer``: rest-pose alignment, root scaling, world -> pose-bone channels;
- ``proportions``: hands and feet onto the solve's, height-scaled (arm and leg IK; "match hands
  and feet");
- ``contacts``: planted feet stay planted (contact detection, root correction, leg IK);
- ``ik``: the two-bone limb IK both passes use.

Not to be confused with ``training/data/retarget.py``, which brings motion-capture corpora
(other skeletons) onto the SMPL body to make training data: the opposite direction.
"""

from .contacts import detect_contacts, plant_feet  # noqa: F401
from .ik import two_bone_ik  # noqa: F401
from .mapping import (BoneMapping, MappingError, auto_mapping, list_presets,  # noqa: F401
                      PRESETS_DIR, REQUIRED_JOINTS)
from .proportions import match_hands_and_feet  # noqa: F401
from .rig import RigError, RigRest  # noqa: F401
from .transfer import (RetargetPlan, RigMotion, SourcePose, plan_retarget,  # noqa: F401
                       retarget_motion, swing_rotations)
