//! Semantic Fusion: the probabilistic ensemble of labels and scores (paper Sec. 3.3, Alg. 3).
//!
//! With conditional independence between modalities and a class prior `p` (uniform: 1/3), the
//! fused score of class y over L agreeing modalities is `prod(s_i) / p^(L-1)`. Only top-class
//! scores are known, so the release's case table is (s3d: LiDAR, sl / sr: left / right view):
//!
//! | case | label | score |
//! | --- | --- | --- |
//! | one view, same label as 3D | 3D | s3d * s2d / p |
//! | one view, different label | 2D | s2d |
//! | both views, all agree | 3D | s3d * sl * sr / p^2 |
//! | both, 3D agrees with one view only | 3D | s3d * s_that_view / p |
//! | both, 3D differs, views agree | 2D | sl * sr / p |
//! | all differ | label of max(sl, sr) | that max |
//!
//! Scores may exceed 1: they only rank. Where `sl == sr` in the last row, the left view wins.

use geometry::Class;

/// A label and its (top-class) score.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Labelled {
    pub class: Class,
    pub score: f64,
}

impl Labelled {
    pub fn new(class: Class, score: f64) -> Self {
        Labelled { class, score }
    }
}

/// Fuse a 3D detection's label and score with those of the 2D boxes matched to it in the left and
/// right view (at least one should be given; with none, the 3D label and score are returned).
pub fn fuse(lidar: Labelled, left: Option<Labelled>, right: Option<Labelled>, prior: f64) -> Labelled {
    let Labelled { class: c3, score: s3 } = lidar;
    match (left, right) {
        (None, None) => lidar,
        (Some(v), None) | (None, Some(v)) => {
            if v.class == c3 {
                Labelled::new(c3, s3 * v.score / prior)
            } else {
                v
            }
        }
        (Some(l), Some(r)) => match (l.class == c3, r.class == c3) {
            (true, true) => Labelled::new(c3, s3 * l.score * r.score / (prior * prior)),
            (true, false) => Labelled::new(c3, s3 * l.score / prior),
            (false, true) => Labelled::new(c3, s3 * r.score / prior),
            (false, false) => fuse_views(l, r, prior),
        },
    }
}

/// The two image views alone (also Detection Recovery's rule): they agree -> that label with
/// `sl * sr / prior`; they differ -> the more confident view (the left one on a tie).
pub fn fuse_views(l: Labelled, r: Labelled, prior: f64) -> Labelled {
    if l.class == r.class {
        Labelled::new(l.class, l.score * r.score / prior)
    } else if r.score > l.score {
        r
    } else {
        l
    }
}
