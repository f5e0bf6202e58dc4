"""The estimator's steps after the network: each reads what an object's own depth points say
about its pose and corrects the network's prediction where they are clear. All numpy; ``heading``
and ``up`` read the answers of small torch networks of their own
(``gpv_pose_core.model.heading_net``, ``gpv_pose_core.model.up_net``), which the estimator runs.

In the order :class:`~gpv_pose_core.PoseEstimator` runs them (``REFINEMENT_ATTRIBUTES``):

- ``heading`` (cameras; mugs given a network of one's own): turn about the up axis where the
  heading network is confident of a large turn (the face and handle steps then polish it);
- ``up`` (cameras, bowls, mugs): tilt the frame onto the up axis the category's up network
  reads;
- ``handle`` (mugs): turn about the up axis toward the handle, centre on the body's axis;
- ``faces`` (cameras): snap the rotation to the flat faces;
- ``laptop`` (laptops): turn the rotation onto the base's and the lid's planes;
- ``axis`` (bottles, cans): turn the up axis onto the axis of revolution the normals meet;
- ``box`` (every object): move the box's centre and size toward the points' extent.

``planes`` holds the plane fit and RANSAC search of ``faces`` and ``laptop``, ``checks`` the
input and settings checks all of them share. None of this is part of GPV-Pose; each step is on by
default and has its own ``refine_*`` switch.
"""
