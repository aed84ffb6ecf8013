//! The scored frames as files, for other methods to be scored on the very same
//! points: `DIR/<world>/<frame:04>.pcd`, binary PCD with fields `x y z label`
//! (label 1 ground, 2 below the ground, 3 obstacle), in a sensor-centred frame
//! (the rover frame moved so the camera is at the origin, z up, as LiDAR
//! ground segmenters expect), and `DIR/index.json` with the sensor height and
//! the files of each world.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use protocol::camera::Extrinsics;

use super::{export_error, EvalError};

/// Writes the frames of an evaluation; [`Exporter::finish`] writes the index.
pub struct Exporter {
    dir: PathBuf,
    camera: [f32; 3],
    worlds: BTreeMap<String, Vec<String>>,
    buf: Vec<u8>,
}

impl Exporter {
    /// Creates `dir`; points are exported relative to the camera at `mount` (rover frame).
    pub fn create(dir: &Path, mount: &Extrinsics) -> Result<Exporter, EvalError> {
        std::fs::create_dir_all(dir).map_err(|e| export_error(dir, e))?;
        Ok(Exporter { dir: dir.to_path_buf(), camera: [mount.x_m, mount.y_m, mount.height_m], worlds: BTreeMap::new(), buf: Vec::new() })
    }

    /// Writes one frame's points (rover frame) with their truth labels.
    pub fn frame(&mut self, world: &str, frame: usize, points: &[([f32; 3], u32)]) -> Result<(), EvalError> {
        let dir = self.dir.join(world);
        std::fs::create_dir_all(&dir).map_err(|e| export_error(&dir, e))?;
        let name = format!("{frame:04}.pcd");
        self.buf.clear();
        self.buf.extend_from_slice(
            format!(
                "# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS x y z label\nSIZE 4 4 4 4\nTYPE F F F U\nCOUNT 1 1 1 1\nWIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA binary\n",
                n = points.len()
            )
            .as_bytes(),
        );
        for (q, label) in points {
            for k in 0..3 {
                self.buf.extend_from_slice(&(q[k] - self.camera[k]).to_le_bytes());
            }
            self.buf.extend_from_slice(&label.to_le_bytes());
        }
        let path = dir.join(&name);
        std::fs::write(&path, &self.buf).map_err(|e| export_error(&path, e))?;
        self.worlds.entry(world.to_string()).or_default().push(name);
        Ok(())
    }

    /// Writes `index.json`.
    pub fn finish(self) -> Result<(), EvalError> {
        let index = serde_json::json!({"sensor_height_m": self.camera[2], "worlds": self.worlds});
        let path = self.dir.join("index.json");
        std::fs::write(&path, serde_json::to_vec_pretty(&index).expect("JSON of strings and numbers")).map_err(|e| export_error(&path, e))
    }
}
