//! Networks as Burn modules. PointPillars is being built (issue 6); nothing here yet.
