//! Semantic Fusion, the release's table row by row, against hand computations (prior 1/3).

use fusion::semantic::{fuse, Labelled};
use geometry::Class::{Car, Cyclist, Pedestrian};

const P: f64 = 1.0 / 3.0;

fn l(c: geometry::Class, s: f64) -> Labelled {
    Labelled::new(c, s)
}

fn close(a: Labelled, class: geometry::Class, score: f64) {
    assert_eq!(a.class, class, "{a:?}");
    assert!((a.score - score).abs() < 1e-12, "{a:?} want {score}");
}

#[test]
fn one_view_same_label() {
    // s3d * s2d / p = 0.8 * 0.9 * 3 = 2.16, either view.
    close(fuse(l(Car, 0.8), Some(l(Car, 0.9)), None, P), Car, 2.16);
    close(fuse(l(Car, 0.8), None, Some(l(Car, 0.9)), P), Car, 2.16);
}

#[test]
fn one_view_different_label() {
    // The 2D label and score.
    close(fuse(l(Car, 0.8), Some(l(Pedestrian, 0.7)), None, P), Pedestrian, 0.7);
    close(fuse(l(Cyclist, 0.8), None, Some(l(Car, 0.6)), P), Car, 0.6);
}

#[test]
fn both_views_all_agree() {
    // s3d * sl * sr / p^2 = 0.5 * 0.6 * 0.7 * 9 = 1.89.
    close(fuse(l(Cyclist, 0.5), Some(l(Cyclist, 0.6)), Some(l(Cyclist, 0.7)), P), Cyclist, 1.89);
}

#[test]
fn both_views_3d_agrees_with_one() {
    // s3d * s_that_view / p: 0.5 * 0.6 * 3 = 0.9 (left agrees); 0.5 * 0.7 * 3 = 1.05 (right).
    close(fuse(l(Car, 0.5), Some(l(Car, 0.6)), Some(l(Pedestrian, 0.95)), P), Car, 0.9);
    close(fuse(l(Car, 0.5), Some(l(Cyclist, 0.95)), Some(l(Car, 0.7)), P), Car, 1.05);
}

#[test]
fn both_views_agree_3d_differs() {
    // sl * sr / p = 0.6 * 0.7 * 3 = 1.26, the 2D label.
    close(fuse(l(Car, 0.99), Some(l(Pedestrian, 0.6)), Some(l(Pedestrian, 0.7)), P), Pedestrian, 1.26);
}

#[test]
fn all_differ() {
    // The label of max(sl, sr), that max.
    close(fuse(l(Car, 0.99), Some(l(Pedestrian, 0.6)), Some(l(Cyclist, 0.7)), P), Cyclist, 0.7);
    close(fuse(l(Car, 0.99), Some(l(Pedestrian, 0.8)), Some(l(Cyclist, 0.7)), P), Pedestrian, 0.8);
    // A tie goes to the left view.
    close(fuse(l(Car, 0.99), Some(l(Pedestrian, 0.7)), Some(l(Cyclist, 0.7)), P), Pedestrian, 0.7);
}

#[test]
fn no_view_and_other_prior() {
    close(fuse(l(Car, 0.42), None, None, P), Car, 0.42);
    // prior 0.5: 0.8 * 0.9 / 0.5 = 1.44; 0.5 * 0.6 * 0.7 / 0.25 = 0.84.
    close(fuse(l(Car, 0.8), Some(l(Car, 0.9)), None, 0.5), Car, 1.44);
    close(fuse(l(Car, 0.5), Some(l(Car, 0.6)), Some(l(Car, 0.7)), 0.5), Car, 0.84);
}
