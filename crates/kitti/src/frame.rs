//! A KITTI object root and the frames in it.

use crate::{read_calib, read_objects, read_points, Error, Object, Result, ScoreColumn};
use geometry::{Calib, ImageSize};
use image::RgbImage;
use std::path::{Path, PathBuf};

/// A KITTI object root: either the folder holding `training/` or `training/` itself.
#[derive(Debug, Clone)]
pub struct KittiRoot {
    pub split_dir: PathBuf,
}

/// Everything one frame holds. The right image and the labels are optional.
#[derive(Debug, Clone)]
pub struct Frame {
    pub id: String,
    pub points: Vec<[f32; 4]>,
    pub left: RgbImage,
    pub right: Option<RgbImage>,
    pub calib: Calib,
    pub labels: Option<Vec<Object>>,
}

impl Frame {
    pub fn left_size(&self) -> ImageSize {
        ImageSize::new(self.left.width(), self.left.height())
    }
}

impl KittiRoot {
    pub fn new(root: &Path) -> Result<KittiRoot> {
        let training = root.join("training");
        let split_dir = if training.is_dir() { training } else { root.to_path_buf() };
        if !split_dir.join("calib").is_dir() {
            return Err(Error::file(root, "not a KITTI object root: no calib/ folder in it or in its training/"));
        }
        Ok(KittiRoot { split_dir })
    }

    pub fn path(&self, folder: &str, id: &str, ext: &str) -> PathBuf {
        self.split_dir.join(folder).join(format!("{id}.{ext}"))
    }

    pub fn calib(&self, id: &str) -> Result<Calib> {
        read_calib(&self.path("calib", id, "txt"))
    }

    /// Ground-truth labels, or `None` when the frame has no label file.
    pub fn labels(&self, id: &str) -> Result<Option<Vec<Object>>> {
        let p = self.path("label_2", id, "txt");
        if !p.exists() {
            return Ok(None);
        }
        read_objects(&p, ScoreColumn::Label).map(Some)
    }

    pub fn points(&self, id: &str) -> Result<Vec<[f32; 4]>> {
        read_points(&self.path("velodyne", id, "bin"))
    }

    /// Size of image_2 (read from the PNG header only).
    pub fn left_size(&self, id: &str) -> Result<ImageSize> {
        read_image_size(&self.path("image_2", id, "png"))
    }

    pub fn right_size(&self, id: &str) -> Result<Option<ImageSize>> {
        let p = self.path("image_3", id, "png");
        if !p.exists() {
            return Ok(None);
        }
        read_image_size(&p).map(Some)
    }

    pub fn frame(&self, id: &str) -> Result<Frame> {
        let right_path = self.path("image_3", id, "png");
        Ok(Frame {
            id: id.to_string(),
            points: self.points(id)?,
            left: read_image(&self.path("image_2", id, "png"))?,
            right: if right_path.exists() { Some(read_image(&right_path)?) } else { None },
            calib: self.calib(id)?,
            labels: self.labels(id)?,
        })
    }

    /// Frame ids present in `calib/`, sorted.
    pub fn frame_ids(&self) -> Result<Vec<String>> {
        crate::list_ids(&self.split_dir.join("calib"))
    }
}

pub fn read_image(path: &Path) -> Result<RgbImage> {
    let img = image::ImageReader::open(path)
        .map_err(|e| Error::file(path, format!("cannot open image: {e}")))?
        .with_guessed_format()
        .map_err(|e| Error::file(path, format!("cannot read image: {e}")))?
        .decode()
        .map_err(|e| Error::file(path, format!("cannot decode image: {e}")))?;
    Ok(img.to_rgb8())
}

pub fn read_image_size(path: &Path) -> Result<ImageSize> {
    let (w, h) = image::ImageReader::open(path)
        .map_err(|e| Error::file(path, format!("cannot open image: {e}")))?
        .with_guessed_format()
        .map_err(|e| Error::file(path, format!("cannot read image: {e}")))?
        .into_dimensions()
        .map_err(|e| Error::file(path, format!("cannot read image size: {e}")))?;
    Ok(ImageSize::new(w, h))
}
