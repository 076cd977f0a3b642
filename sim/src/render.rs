//! `gallop render-sensors`: what one robot's sensors see on one tile, as PNG files a person
//! can look at.
//!
//! The robot is placed on the tile's approach, facing the obstacle; the files are the front
//! depth image as the policy gets it (noise model on), the five cube-map faces, and a top
//! view of the tile (a height map from downward rays, the robot marked). Depth maps are
//! grey, near bright and far dark, invalid (0) black; small images are scaled up by pixel
//! repetition.
use crate::env::{EnvConfig, VecEnv};
use crate::robot::RobotModel;
use crate::sensors::CUBE_FACES;
use crate::sim::SimConfig;
use crate::terrain::TerrainKind;
use rapier3d::math::{Rotation, Vector};
use rapier3d::prelude::Ray;
use std::path::{Path, PathBuf};

/// Writes an 8-bit greyscale PNG of `img` (`[h, w]`), mapping `[0, far]` to bright..dark
/// (0 itself, an invalid reading, to black), each pixel repeated `scale` times.
pub fn write_depth_png(
    path: &Path,
    img: &[f32],
    h: usize,
    w: usize,
    far: f32,
    scale: usize,
) -> Result<(), String> {
    let grey: Vec<u8> =
        img.iter()
            .map(|&d| {
                if d <= 0.0 { 0 } else { (255.0 * (1.0 - (d / far).clamp(0.0, 1.0) * 0.85)) as u8 }
            })
            .collect();
    write_grey_png(path, &grey, h, w, scale)
}

fn write_grey_png(
    path: &Path,
    grey: &[u8],
    h: usize,
    w: usize,
    scale: usize,
) -> Result<(), String> {
    let (sh, sw) = (h * scale, w * scale);
    let mut data = vec![0u8; sh * sw];
    for i in 0..sh {
        for j in 0..sw {
            data[i * sw + j] = grey[(i / scale) * w + j / scale];
        }
    }
    let file = std::fs::File::create(path).map_err(|e| format!("{}: {e}", path.display()))?;
    let mut enc = png::Encoder::new(std::io::BufWriter::new(file), sw as u32, sh as u32);
    enc.set_color(png::ColorType::Grayscale);
    enc.set_depth(png::BitDepth::Eight);
    let mut writer = enc.write_header().map_err(|e| format!("{}: {e}", path.display()))?;
    writer.write_image_data(&data).map_err(|e| format!("{}: {e}", path.display()))?;
    writer.finish().map_err(|e| format!("{}: {e}", path.display()))
}

/// Renders the sensors of one robot on a `kind` tile at `difficulty` into `out_dir`; returns
/// the files written.
pub fn render_sensors(
    env_cfg: &EnvConfig,
    sim: &SimConfig,
    kind: TerrainKind,
    difficulty: f32,
    out_dir: &Path,
) -> Result<Vec<PathBuf>, String> {
    if !(0.0..=2.0).contains(&difficulty) {
        return Err(format!("--difficulty {difficulty}: expected a value in [0, 2]"));
    }
    std::fs::create_dir_all(out_dir).map_err(|e| format!("{}: {e}", out_dir.display()))?;
    let mut cfg = env_cfg.clone();
    cfg.num_envs = 1;
    cfg.terrain = env_cfg.terrain.one_tile(kind, difficulty);
    cfg.sensors.enabled = true;
    cfg.sensors.depth.blind_prob = 0.0;
    cfg.sensors.depth.z_offset_prob = 0.0;
    cfg.domain_rand.enabled = false;
    let mut env = VecEnv::new(&RobotModel::lite3(), sim, &cfg, 1);
    env.set_level(0, 1);
    let tile = env.terrain().expect("terrain on").tile(1, 0).clone();
    let tc = &cfg.terrain;
    // On the approach, 0.6 m before the obstacle, facing it.
    let pos = Vector::new(
        tile.origin[0] + tc.obstacle_start - 0.6,
        tile.origin[1] + tc.tile_width / 2.0,
        tile.spawn_z + cfg.init_height,
    );
    let q = cfg.default_q();
    env.place(0, pos, Rotation::IDENTITY, &q);
    let (_, depth) = env.depth_frame(0).expect("sensors on");
    let (_, cube) = env.cube_frame(0).expect("sensors on");
    let mut files = Vec::new();
    let [h, w] = cfg.sensors.depth.resolution;
    let p = out_dir.join("depth.png");
    write_depth_png(&p, depth, h, w, cfg.sensors.depth.far, (256 / w).max(1))?;
    files.push(p);
    let n = cfg.sensors.cube.resolution;
    for (f, name) in CUBE_FACES.iter().enumerate() {
        let p = out_dir.join(format!("cube_{name}.png"));
        write_depth_png(
            &p,
            &cube[f * n * n..(f + 1) * n * n],
            n,
            n,
            cfg.sensors.cube.range,
            (192 / n).max(1),
        )?;
        files.push(p);
    }
    // Top view: heights over the tile at 2 cm, from rays cast down from 3 m.
    let res = 0.02;
    let (tw, th) = ((tc.tile_length / res) as usize, (tc.tile_width / res) as usize);
    let qp = env.ray_scene();
    let (lo, hi) = (-tc.pit_depth, 1.5f32);
    let mut grey = vec![0u8; th * tw];
    for i in 0..th {
        for j in 0..tw {
            // Image row 0 at the tile's +y edge, x to the right.
            let x = tile.origin[0] + (j as f32 + 0.5) * res;
            let y = tile.origin[1] + tc.tile_width - (i as f32 + 0.5) * res;
            let ray = Ray::new(Vector::new(x, y, 3.0), -Vector::Z);
            let t = qp.cast(&ray, 10.0);
            let z = if t < 10.0 { 3.0 - t } else { lo };
            grey[i * tw + j] = (255.0 * ((z - lo) / (hi - lo)).clamp(0.0, 1.0)) as u8;
        }
    }
    // The robot: a dark square at its base position.
    let (ri, rj) = (
        ((tile.origin[1] + tc.tile_width - pos.y) / res) as i64,
        ((pos.x - tile.origin[0]) / res) as i64,
    );
    for di in -6..=6 {
        for dj in -10..=10 {
            let (i, j) = (ri + di, rj + dj);
            if (0..th as i64).contains(&i) && (0..tw as i64).contains(&j) {
                grey[i as usize * tw + j as usize] = 0;
            }
        }
    }
    let p = out_dir.join("top.png");
    write_grey_png(&p, &grey, th, tw, 1)?;
    files.push(p);
    Ok(files)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn writes_readable_pngs() {
        let dir = std::env::temp_dir().join(format!("gallop-render-{}", std::process::id()));
        let files = render_sensors(
            &EnvConfig::default(),
            &SimConfig::default(),
            TerrainKind::Overhang,
            1.0,
            &dir,
        )
        .unwrap();
        assert_eq!(files.len(), 7);
        for f in &files {
            let dec = png::Decoder::new(std::io::BufReader::new(std::fs::File::open(f).unwrap()));
            let reader = dec.read_info().unwrap();
            assert!(reader.info().width > 0 && reader.info().height > 0);
        }
        let e = render_sensors(
            &EnvConfig::default(),
            &SimConfig::default(),
            TerrainKind::Gap,
            3.0,
            &dir,
        )
        .unwrap_err();
        assert!(e.contains("--difficulty 3"), "{e}");
        std::fs::remove_dir_all(&dir).ok();
    }
}
