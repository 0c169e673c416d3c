"""Registration: a query image to its candidate training frames, and where that puts the camera.

- `features`: local features (ORB, SIFT, XFeat) behind one small protocol, and their matchers;
- `register`: one image to another (matches + RANSAC) and the similarity placement;
- `packing`: a sub-map's keypoints, factors and pair registrations as the plain arrays of its file;
- `camera`: the camera model (intrinsics, each training frame's fitted pose) and the query's PnP pose.

The search (`skyloc.search.verify`) chooses the candidates and runs these stages; the learner fits the poses.
"""
