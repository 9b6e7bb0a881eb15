//! Pictures of a frame and of a training run: the left image with projected 3D boxes, a legend
//! strip, and a bird's-eye view of the points with the same boxes (one colour per source: ground
//! truth first, then each detection set); the localizer's training curves.

use anyhow::{Context, Result};
use geometry::{Box3d, Calib, Class, View};
use image::{Rgb, RgbImage};
use imageproc::drawing::draw_line_segment_mut;
use kitti::{read_objects, KittiRoot, ScoreColumn};
use nalgebra::Vector4;
use std::path::PathBuf;

/// Ground truth, then one colour per --dets source.
pub const PALETTE: [[u8; 3]; 6] = [[40, 230, 70], [255, 60, 60], [60, 160, 255], [255, 200, 0], [230, 80, 255], [0, 230, 230]];
/// Bird's-eye view extent in the LiDAR frame: x forward 0..70 m, y -40..40 m.
pub const BEV_X: (f64, f64) = (0.0, 70.0);
pub const BEV_Y: (f64, f64) = (-40.0, 40.0);
pub const LEGEND_H: u32 = 28;
/// Scale of legend text (the 8x8 bitmap font).
const TEXT_SCALE: u32 = 2;

struct Source {
    name: String,
    colour: Rgb<u8>,
    boxes: Vec<(Box3d, String)>,
}

/// The drawing of frame `id` as PNG bytes: ground truth (with `gt`), then each of `dets` (a
/// result file, or a folder holding `<id>.txt`), boxes with at least `min_score`. Also (width,
/// height, boxes drawn, sources).
pub fn frame_png(root: &KittiRoot, id: &str, dets: &[PathBuf], min_score: f64, gt: bool) -> Result<(Vec<u8>, (u32, u32, usize, usize))> {
    let frame = root.frame(id)?;
    let calib = &frame.calib;
    let mut sources = Vec::new();
    if gt {
        let labels = frame.labels.clone().unwrap_or_default();
        let boxes = labels.iter().filter(|o| o.class().is_some()).map(|o| (o.box3d(calib), o.kind.clone())).collect();
        sources.push(Source { name: "ground truth".into(), colour: Rgb(PALETTE[0]), boxes });
    }
    for (k, d) in dets.iter().enumerate() {
        let file = if d.is_dir() { d.join(format!("{id}.txt")) } else { d.clone() };
        let objs = if file.exists() || !d.is_dir() { read_objects(&file, ScoreColumn::Optional)? } else { Vec::new() };
        let boxes = objs
            .iter()
            .filter(|o| o.class().is_some() && o.score.unwrap_or(1.0) >= min_score && o.hwl[0] > 0.0)
            .map(|o| (o.box3d(calib), o.kind.clone()))
            .collect();
        let name = d.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_else(|| d.display().to_string());
        // Ground truth keeps the first colour; the sources cycle through the others.
        sources.push(Source { name, colour: Rgb(PALETTE[1 + k % (PALETTE.len() - 1)]), boxes });
    }
    let img = render(&frame, &sources);
    let mut png = Vec::new();
    img.write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png).context("encoding PNG")?;
    let n: usize = sources.iter().map(|s| s.boxes.len()).sum();
    Ok((png, (img.width(), img.height(), n, sources.len())))
}

/// Pixel scale of the bird's-eye view for an image of width `w`.
pub fn bev_scale(w: u32) -> f64 {
    w as f64 / (BEV_Y.1 - BEV_Y.0)
}

/// Where a LiDAR (x, y) lands in the whole picture, whose image part is `img_h` high.
pub fn bev_pixel(x: f64, y: f64, w: u32, img_h: u32) -> (f32, f32) {
    let s = bev_scale(w);
    let top = (img_h + LEGEND_H) as f64;
    (((BEV_Y.1 - y) * s) as f32, (top + (BEV_X.1 - x) * s) as f32)
}

fn render(frame: &kitti::Frame, sources: &[Source]) -> RgbImage {
    let (w, h) = (frame.left.width(), frame.left.height());
    let bev_h = ((BEV_X.1 - BEV_X.0) * bev_scale(w)).round() as u32;
    let mut img = RgbImage::from_pixel(w, h + LEGEND_H + bev_h, Rgb([12, 12, 16]));
    image::imageops::replace(&mut img, &frame.left, 0, 0);
    draw_bev_points(&mut img, frame, h);
    draw_bev_grid(&mut img, w, h, camera_fov(&frame.calib, w, h));
    for s in sources {
        for (b, _) in &s.boxes {
            draw_projected_box(&mut img, &frame.calib, b, s.colour, h);
            draw_bev_box(&mut img, b, s.colour, w, h);
        }
    }
    // Legend strip: frame id, then each source in its colour with its box counts.
    let mut x = 6;
    x = draw_text(&mut img, x, h + 6, &format!("{}  ", frame.id), Rgb([230, 230, 230]));
    for s in sources {
        let mut counts = [0usize; 3];
        for (_, kind) in &s.boxes {
            if let Some(c) = Class::from_name(kind) {
                counts[c.index()] += 1;
            }
        }
        let parts: Vec<String> = [(2, "car"), (0, "ped"), (1, "cyc")]
            .iter()
            .filter(|(k, _)| counts[*k] > 0)
            .map(|(k, n)| format!("{} {n}", counts[*k]))
            .collect();
        let parts = if parts.is_empty() { "none".to_string() } else { parts.join(" ") };
        let text = format!("{}: {parts}   ", s.name);
        x = draw_text(&mut img, x, h + 6, &text, s.colour);
    }
    img
}

/// Thick line: the segment and its one-pixel neighbours.
fn thick_line(img: &mut RgbImage, a: (f32, f32), b: (f32, f32), c: Rgb<u8>) {
    for (dx, dy) in [(0.0, 0.0), (1.0, 0.0), (0.0, 1.0), (-1.0, 0.0), (0.0, -1.0)] {
        draw_line_segment_mut(img, (a.0 + dx, a.1 + dy), (b.0 + dx, b.1 + dy), c);
    }
}

/// The 12 edges of a box projected into the left image; edges are cut where they cross the
/// near plane, and drawing stays within the image part of the picture.
fn draw_projected_box(img: &mut RgbImage, calib: &Calib, b: &Box3d, c: Rgb<u8>, img_h: u32) {
    const NEAR: f64 = 0.1;
    let m = calib.lidar_to_image(View::Left);
    let q: Vec<_> = b.corners().iter().map(|p| m * Vector4::new(p.x, p.y, p.z, 1.0)).collect();
    let (w, h) = (img.width() as f32, img_h as f32 - 1.0);
    for (i, j) in Box3d::EDGES {
        let (mut a, mut e) = (q[i], q[j]);
        if a.z < NEAR && e.z < NEAR {
            continue;
        }
        if a.z < NEAR {
            a += (e - a) * ((NEAR - a.z) / (e.z - a.z));
        } else if e.z < NEAR {
            e += (a - e) * ((NEAR - e.z) / (a.z - e.z));
        }
        let pa = ((a.x / a.z) as f32, (a.y / a.z) as f32);
        let pb = ((e.x / e.z) as f32, (e.y / e.z) as f32);
        // Keep the line off the legend and the bird's-eye view below the image.
        if let Some((pa, pb)) = clip_segment(pa, pb, (1.0, 1.0, w - 2.0, h - 1.0)) {
            thick_line(img, pa, pb, c);
        }
    }
}

/// Liang-Barsky clipping of a segment to the rectangle (x1, y1, x2, y2).
fn clip_segment(a: (f32, f32), b: (f32, f32), r: (f32, f32, f32, f32)) -> Option<((f32, f32), (f32, f32))> {
    let (dx, dy) = (b.0 - a.0, b.1 - a.1);
    let (mut t0, mut t1) = (0.0f32, 1.0f32);
    for (p, q) in [(-dx, a.0 - r.0), (dx, r.2 - a.0), (-dy, a.1 - r.1), (dy, r.3 - a.1)] {
        if p == 0.0 {
            if q < 0.0 {
                return None;
            }
        } else {
            let t = q / p;
            if p < 0.0 {
                t0 = t0.max(t);
            } else {
                t1 = t1.min(t);
            }
        }
    }
    (t0 <= t1 && t0.is_finite() && t1.is_finite())
        .then(|| ((a.0 + t0 * dx, a.1 + t0 * dy), (a.0 + t1 * dx, a.1 + t1 * dy)))
}

fn draw_bev_box(img: &mut RgbImage, b: &Box3d, c: Rgb<u8>, w: u32, img_h: u32) {
    let corners = b.bev_corners();
    let px: Vec<(f32, f32)> = corners.iter().map(|&(x, y)| bev_pixel(x, y, w, img_h)).collect();
    // Boxes beyond the view's 70 m x 80 m are cut at its edge (never drawn over the image).
    let area = (1.0, (img_h + LEGEND_H) as f32 + 1.0, w as f32 - 2.0, img.height() as f32 - 2.0);
    let mut seg = |a: (f32, f32), e: (f32, f32)| {
        if let Some((a, e)) = clip_segment(a, e, area) {
            thick_line(img, a, e, c);
        }
    };
    for i in 0..4 {
        seg(px[i], px[(i + 1) % 4]);
    }
    // Heading: from the centre to the middle of the front edge.
    let centre = bev_pixel(b.x, b.y, w, img_h);
    let front = ((px[0].0 + px[3].0) * 0.5, (px[0].1 + px[3].1) * 0.5);
    seg(centre, front);
}

/// Points coloured by height (blue low, yellow high), brighter with reflectance.
fn draw_bev_points(img: &mut RgbImage, frame: &kitti::Frame, img_h: u32) {
    let w = img.width();
    for p in &frame.points {
        let (x, y) = (p[0] as f64, p[1] as f64);
        if !(BEV_X.0..BEV_X.1).contains(&x) || !(BEV_Y.0..BEV_Y.1).contains(&y) {
            continue;
        }
        let (u, v) = bev_pixel(x, y, w, img_h);
        let t = ((p[2] + 2.5) / 3.5).clamp(0.0, 1.0);
        let k = 0.6 + 0.4 * p[3].clamp(0.0, 1.0);
        let col = Rgb([(255.0 * t * k) as u8, ((130.0 + 110.0 * t) * k) as u8, (255.0 * (1.0 - t) * k) as u8]);
        // 2x2 dots: single pixels vanish when the picture is scaled down.
        for (du, dv) in [(0, 0), (1, 0), (0, 1), (1, 1)] {
            let (u, v) = (u as u32 + du, v as u32 + dv);
            if u < w && v < img.height() && v >= img_h + LEGEND_H {
                img.put_pixel(u, v, col);
            }
        }
    }
}

/// Bearings (LiDAR yaw) of the left image's left and right edges at the principal row.
fn camera_fov(calib: &Calib, w: u32, h: u32) -> Option<[f64; 2]> {
    let p = calib.p_of(View::Left);
    let k = p.fixed_view::<3, 3>(0, 0).into_owned().try_inverse()?;
    let bearing = |u: f64| {
        let d = calib.rect_dir_to_lidar(k * nalgebra::Vector3::new(u, h as f64 * 0.5, 1.0));
        d.y.atan2(d.x)
    };
    Some([bearing(0.0), bearing(w as f64)])
}

/// Range rings every 10 m and the camera's position.
fn draw_bev_grid(img: &mut RgbImage, w: u32, img_h: u32, fov: Option<[f64; 2]>) {
    let grey = Rgb([70, 70, 80]);
    for r in (10..=70).step_by(10) {
        let r = r as f64;
        let steps = 360;
        let mut prev = None;
        for k in 0..=steps {
            let a = -std::f64::consts::FRAC_PI_2 + std::f64::consts::PI * k as f64 / steps as f64;
            let p = bev_pixel(r * a.cos(), r * a.sin(), w, img_h);
            if let Some(q) = prev {
                draw_line_segment_mut(img, q, p, grey);
            }
            prev = Some(p);
        }
        // Label on the ring, at most 20 m to the left: clear of the road ahead, inside the view.
        let y = (r * 70f64.to_radians().sin()).min(20.0);
        let (u, v) = bev_pixel((r * r - y * y).sqrt(), y, w, img_h);
        draw_text(img, u as u32 + 4, (v as u32).saturating_sub(18), &format!("{}m", r as u32), grey);
    }
    // The left camera's field of view: the image's left and right edges.
    if let Some(fov) = fov {
        for a in fov {
            let end = bev_pixel(BEV_X.1 * a.cos(), BEV_X.1 * a.sin(), w, img_h);
            draw_line_segment_mut(img, bev_pixel(0.0, 0.0, w, img_h), end, Rgb([110, 110, 60]));
        }
    }
    let (u, v) = bev_pixel(0.0, 0.0, w, img_h);
    imageproc::drawing::draw_filled_circle_mut(img, (u as i32, v as i32 - 4), 4, Rgb([255, 255, 255]));
}

/// Draw text with the 8x8 bitmap font; returns the x after the text.
fn draw_text(img: &mut RgbImage, x0: u32, y0: u32, text: &str, c: Rgb<u8>) -> u32 {
    use font8x8::UnicodeFonts;
    let mut x = x0;
    for ch in text.chars() {
        if let Some(glyph) = font8x8::BASIC_FONTS.get(ch) {
            for (row, bits) in glyph.iter().enumerate() {
                for col in 0..8 {
                    if bits & (1 << col) != 0 {
                        for sy in 0..TEXT_SCALE {
                            for sx in 0..TEXT_SCALE {
                                let (px, py) = (x + col * TEXT_SCALE + sx, y0 + row as u32 * TEXT_SCALE + sy);
                                if px < img.width() && py < img.height() {
                                    img.put_pixel(px, py, c);
                                }
                            }
                        }
                    }
                }
            }
        }
        x += 8 * TEXT_SCALE;
    }
    x
}

/// The training curve as PNG bytes: the mean training loss per epoch (left panel) and the
/// validation IoU_3D per epoch, overall and per class (right panel).
pub fn training_curve(history: &[train::run::EpochRecord]) -> Vec<u8> {
    const W: u32 = 1000;
    const H: u32 = 420;
    let mut img = RgbImage::from_pixel(W, H, Rgb([24, 24, 28]));
    let loss: Vec<f64> = history.iter().map(|r| r.loss as f64).collect();
    let iou = |f: &dyn Fn(&train::run::EpochRecord) -> Option<f64>| -> Vec<Option<f64>> { history.iter().map(f).collect() };
    let lmax = loss.iter().cloned().fold(f64::MIN, f64::max).max(1e-9);
    let panels = [(20u32, "training loss", lmax), (W / 2 + 10, "validation IoU_3D", 1.0)];
    for (x0, title, ymax) in panels {
        let (x1, y0, y1) = (x0 + W / 2 - 40, 50u32, H - 40);
        for (a, b) in [((x0, y1), (x1, y1)), ((x0, y0), (x0, y1))] {
            draw_line_segment_mut(&mut img, (a.0 as f32, a.1 as f32), (b.0 as f32, b.1 as f32), Rgb([160, 160, 160]));
        }
        draw_text(&mut img, x0, 14, title, Rgb([230, 230, 230]));
        draw_text(&mut img, x0 + 4, y0 - 20, &format!("{ymax:.3}"), Rgb([140, 140, 140]));
        draw_text(&mut img, x1 - 120, y1 + 12, &format!("epoch {}", history.len()), Rgb([140, 140, 140]));
    }
    let plot = |img: &mut RgbImage, x0: u32, ymax: f64, vals: &[Option<f64>], c: Rgb<u8>| {
        let (x1, y0, y1) = (x0 + W / 2 - 40, 50f32, (H - 40) as f32);
        let n = vals.len().max(2) - 1;
        let px = |i: usize, v: f64| {
            (x0 as f32 + (x1 - x0) as f32 * i as f32 / n as f32, y1 - (y1 - y0) * (v / ymax).clamp(0.0, 1.0) as f32)
        };
        let mut prev: Option<(f32, f32)> = None;
        for (i, v) in vals.iter().enumerate() {
            let Some(v) = v else {
                prev = None;
                continue;
            };
            let p = px(i, *v);
            if let Some(q) = prev {
                draw_line_segment_mut(img, q, p, c);
            }
            imageproc::drawing::draw_filled_circle_mut(img, (p.0 as i32, p.1 as i32), 2, c);
            prev = Some(p);
        }
    };
    plot(&mut img, 20, lmax, &loss.iter().map(|&v| Some(v)).collect::<Vec<_>>(), Rgb([255, 200, 80]));
    let x0 = W / 2 + 10;
    let lines: [(&str, Vec<Option<f64>>, Rgb<u8>); 4] = [
        ("all", iou(&|r| (r.val.objects > 0).then_some(r.val.mean_iou_3d as f64)), Rgb([255, 255, 255])),
        ("Car", iou(&|r| r.val.class_mean_iou_3d[2].map(f64::from)), Rgb([80, 200, 255])),
        ("Ped", iou(&|r| r.val.class_mean_iou_3d[0].map(f64::from)), Rgb([255, 110, 110])),
        ("Cyc", iou(&|r| r.val.class_mean_iou_3d[1].map(f64::from)), Rgb([120, 230, 120])),
    ];
    let mut lx = x0 + 200;
    for (name, vals, c) in &lines {
        plot(&mut img, x0, 1.0, vals, *c);
        lx = draw_text(&mut img, lx, 14, name, *c) + 12;
    }
    let mut png = Vec::new();
    image::DynamicImage::ImageRgb8(img)
        .write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)
        .expect("PNG encoding to memory does not fail");
    png
}
