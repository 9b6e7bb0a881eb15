//! The CPU engine's sparse convs ([`models::cpu_engine::sparse`]) against its dense ones: a
//! chain of ReLU convs on a mostly empty map (Winograd's tiles, the im2col path, the border),
//! and the activity's growth. PointPillars' whole network both ways on the tiny fixture's real
//! frame: `the_sparse_backbone_equals_the_dense_one` in pointpillars_parity.rs.

use models::cpu_engine::sparse::{empty_maps, Activity};
use models::cpu_engine::{Epilogue, HostConv, Padded};

use testdata::uniform as values;

/// A chain of ReLU convs (stride 2, then Winograd-sized and small stride-1 maps) on maps that are
/// zero but for a few pixels: the sparse path gives the dense path's values everywhere (within
/// rounding), and its activity covers every pixel that differs from the empty canvas's map. The
/// second frame (other pixels) reuses the first frame's output maps with what it wrote there, as
/// PointPillars' CPU engine does: only those pixels are copied back.
#[test]
fn sparse_convs_equal_the_dense_ones() {
    let (h, w, c) = (61, 83, 16);
    let frames: [&[(usize, usize)]; 2] = [&[(0, 0), (30, 40), (31, 40), (60, 82), (12, 70), (45, 3)], &[(5, 5), (30, 41), (50, 20), (60, 0)]];
    let convs: Vec<HostConv> = [(2usize, 16usize), (1, 24), (1, 24), (2, 24), (1, 8)]
        .iter()
        .enumerate()
        .scan(c, |cin, (i, &(stride, cout))| {
            let wt = values(cout * *cin * 9, 10 + i as u64);
            // a positive bias: the empty canvas's maps are not zero
            let b: Vec<f32> = values(cout, 20 + i as u64).iter().map(|v| v.abs() * 0.5).collect();
            let conv = HostConv::from_weights(&wt, [cout, *cin, 3, 3], &b, stride).unwrap();
            *cin = cout;
            Some(conv)
        })
        .collect();
    // the empty canvas's maps (positive biases: they are not zero, and vary near the border)
    let empty = empty_maps(&convs, (h, w, c));
    let mut kept: Vec<Option<(Padded, Activity)>> = vec![None; convs.len()];
    for (f, cells) in frames.iter().enumerate() {
        let mut canvas = Padded::zeros(h, w, c);
        for (i, &(y, x)) in cells.iter().enumerate() {
            let at = canvas.at(y, x);
            canvas.data[at..at + c].copy_from_slice(&values(c, (10 * f + i) as u64 + 1).iter().map(|v| v.abs()).collect::<Vec<_>>());
        }
        let mut dense = canvas.clone();
        let (mut map, mut act) = (canvas, Activity::from_cells(h, w, cells.iter().copied()));
        for (i, conv) in convs.iter().enumerate() {
            let (oh, ow) = conv.out_size(&dense);
            dense = conv.forward(&dense, Padded::zeros(oh, ow, conv.cout), Epilogue::Relu);
            let (out, wrote) = match kept[i].take() {
                Some((m, wrote)) => (m, Some(wrote)),
                None => (Padded::zeros(oh, ow, conv.cout), None),
            };
            let (y, next, wrote) = conv.forward_sparse(&map, &act, &empty[i], out, wrote.as_ref());
            kept[i] = Some((y.clone(), wrote));
            (map, act) = (y, next);
            let scale = dense.data.iter().fold(1.0f32, |m, v| m.max(v.abs()));
            let worst = dense.data.iter().zip(&map.data).map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max);
            assert!(worst < 1e-5 * scale, "frame {f}, conv {i}: max |dense - sparse| {worst} (largest {scale})");
            // pixels the pillars do not reach hold the empty canvas's values in the dense map too
            let mut border_varies = false;
            for y in 0..oh {
                for x in 0..ow {
                    let (at, e) = (dense.at(y, x), empty[i].at(y, x));
                    if !act.px[y * ow + x] {
                        let d = dense.data[at..at + conv.cout].iter().zip(&empty[i].data[e..e + conv.cout]).map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max);
                        assert!(d < 1e-5 * scale, "frame {f}, conv {i}: unreached ({y}, {x}) is {d} off the empty canvas");
                    }
                    border_varies |= empty[i].data[e] != empty[i].data[empty[i].at(oh / 2, ow / 2)];
                }
            }
            assert!(border_varies || i == 0, "conv {i}: the empty canvas's map varies near the border");
            assert!(act.fraction() < 1.0, "frame {f}, conv {i}: something is skipped");
        }
    }
}

#[test]
fn activity_grows_by_the_kernel() {
    let a = Activity::from_cells(8, 8, [(3, 3)]);
    let b = a.through_conv(3, 1);
    assert_eq!(b.px.iter().filter(|&&v| v).count(), 9);
    let s = a.through_conv(3, 2);
    assert_eq!((s.h, s.w), (4, 4));
    // taps of output (1, 1) are input rows / columns 1..=3; of (2, 2): 3..=5
    assert!(s.px[5] && s.px[2 * 4 + 2] && !s.px[0]);
    let corner = Activity::from_cells(8, 8, [(0, 0)]).through_conv(3, 1);
    assert_eq!(corner.px.iter().filter(|&&v| v).count(), 4, "the taps off the map count for nothing");
    // active rows and columns 2..=4: tile columns 0 and 1 of both tile rows
    assert_eq!(b.tiles(4), vec![vec![0, 1], vec![0, 1]]);
    assert_eq!(b.tile_fraction(4), 1.0);
}
