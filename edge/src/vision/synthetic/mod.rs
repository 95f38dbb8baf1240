//! The synthetic maritime scene: a seeded, deterministic renderer of sea, sky, moving
//! specular glare, fog and dusk, with any number of objects (targets and distractors)
//! and exact per-object ground truth, seen from a camera pose the caller gives.
//!
//! The public API is small on purpose, because the tracking suite, the detector's
//! training data and the closed-loop simulator all render through it:
//!
//! - a [`Scene`] describes the world: lighting, sea state, and [`SceneObject`]s, each
//!   with a class, a size in metres and a [`Path`] over frames in world coordinates;
//! - a [`CameraPose`] says where the camera is and where it looks (a robot turning,
//!   rocking or moving changes only the pose);
//! - [`render`]`(&scene, &pose, frame_index)` returns the [`Frame`] (BGR colour plus
//!   depth in millimetres) and one [`ObjectTruth`] per object: its class, its box in
//!   image pixels, and how much of it is visible.
//!
//! World coordinates: metres, `x` east, `y` up, `z` north; the sea surface is
//! `y = 0`. A camera with yaw 0 looks north; yaw is positive turning right (clockwise
//! seen from above, as the robot body frame), pitch positive looking up, roll positive
//! when the right side of the image goes down. The same inputs always give the same
//! bytes: every random choice comes from the scene's seed and the frame index.

pub mod scenarios;

use opencv::core::{
    self, CV_8UC1, CV_8UC3, CV_16SC3, CV_16UC1, Mat, Point, Rect, Scalar, Size, Vector,
};
use opencv::imgproc;
use opencv::prelude::*;

use super::frame::{Frame, FrameError};
use super::geometry::BBox;

/// Image width of the synthetic camera, pixels.
pub const DEFAULT_WIDTH: i32 = 640;
/// Image height of the synthetic camera, pixels.
pub const DEFAULT_HEIGHT: i32 = 480;
/// Focal length of the synthetic camera, pixels (about 65 degrees horizontal field of view).
pub const DEFAULT_FOCAL_PX: f32 = 500.0;
/// Frames per second of the synthetic camera: sets `captured_at_us` and wave motion.
pub const DEFAULT_FPS: f32 = 30.0;
/// An object counts as visible when at least this fraction of its silhouette is seen.
pub const VISIBLE_MIN_FRACTION: f32 = 0.25;
/// The sky and sea are shaded at 1/`BACKGROUND_SUBSAMPLE` resolution and resized up.
const BACKGROUND_SUBSAMPLE: i32 = 4;

/// What an object is. The first five are targets the detector learns; the rest are
/// distractors that look like something but are not.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum ObjectClass {
    Person,
    LifeRing,
    Buoy,
    Boat,
    Debris,
    Foam,
    Glare,
    WaveCrest,
    DarkBlob,
}

impl ObjectClass {
    /// The target classes, in the detector's class-index order.
    pub const TARGETS: [ObjectClass; 5] = [
        ObjectClass::Person,
        ObjectClass::LifeRing,
        ObjectClass::Buoy,
        ObjectClass::Boat,
        ObjectClass::Debris,
    ];
    /// The distractor classes.
    pub const DISTRACTORS: [ObjectClass; 4] = [
        ObjectClass::Foam,
        ObjectClass::Glare,
        ObjectClass::WaveCrest,
        ObjectClass::DarkBlob,
    ];

    /// The class name used on the wire and in datasets (`life_ring`, `wave_crest`, ...).
    pub fn name(self) -> &'static str {
        match self {
            ObjectClass::Person => "person",
            ObjectClass::LifeRing => "life_ring",
            ObjectClass::Buoy => "buoy",
            ObjectClass::Boat => "boat",
            ObjectClass::Debris => "debris",
            ObjectClass::Foam => "foam",
            ObjectClass::Glare => "glare",
            ObjectClass::WaveCrest => "wave_crest",
            ObjectClass::DarkBlob => "dark_blob",
        }
    }

    /// Whether the detector should find this class (as opposed to a distractor).
    pub fn is_target(self) -> bool {
        Self::TARGETS.contains(&self)
    }

    /// The typical width of the class in metres ([`SceneObject::size_m`] scales it).
    pub fn nominal_size_m(self) -> f32 {
        match self {
            ObjectClass::Person => 0.5,
            ObjectClass::LifeRing => 0.75,
            ObjectClass::Buoy => 0.6,
            ObjectClass::Boat => 4.0,
            ObjectClass::Debris => 1.2,
            ObjectClass::Foam => 1.5,
            ObjectClass::Glare => 0.8,
            ObjectClass::WaveCrest => 3.0,
            ObjectClass::DarkBlob => 0.8,
        }
    }
}

/// One key of a [`Path`]: where the object's base is at a frame, world metres.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PathKey {
    pub frame: u32,
    pub x_m: f32,
    pub z_m: f32,
}

/// Where an object is over time: keys interpolated linearly, held before the first
/// and after the last.
#[derive(Debug, Clone, PartialEq)]
pub struct Path {
    pub keys: Vec<PathKey>,
}

impl Path {
    /// An object that stays at one place.
    pub fn fixed(x_m: f32, z_m: f32) -> Self {
        Self {
            keys: vec![PathKey { frame: 0, x_m, z_m }],
        }
    }

    /// Keys from `(frame, x_m, z_m)` triples; they need not be sorted.
    pub fn keys(keys: &[(u32, f32, f32)]) -> Self {
        let mut keys: Vec<PathKey> = keys
            .iter()
            .map(|&(frame, x_m, z_m)| PathKey { frame, x_m, z_m })
            .collect();
        keys.sort_by_key(|k| k.frame);
        Self { keys }
    }

    /// The position `(x_m, z_m)` at a frame.
    pub fn at(&self, frame: f32) -> (f32, f32) {
        let Some(first) = self.keys.first() else {
            return (0.0, 0.0);
        };
        if frame <= first.frame as f32 {
            return (first.x_m, first.z_m);
        }
        for pair in self.keys.windows(2) {
            let (a, b) = (pair[0], pair[1]);
            if frame <= b.frame as f32 {
                let span = (b.frame - a.frame).max(1) as f32;
                let s = (frame - a.frame as f32) / span;
                return (a.x_m + (b.x_m - a.x_m) * s, a.z_m + (b.z_m - a.z_m) * s);
            }
        }
        let last = self.keys[self.keys.len() - 1];
        (last.x_m, last.z_m)
    }
}

/// One object in the scene.
#[derive(Debug, Clone, PartialEq)]
pub struct SceneObject {
    pub class: ObjectClass,
    /// Width in metres; the shape keeps the class's proportions.
    pub size_m: f32,
    pub path: Path,
    /// Amplitude of the vertical bobbing on the waves, metres (0 for none).
    pub bob_m: f32,
}

impl SceneObject {
    /// An object of the class's nominal size at a fixed place, bobbing a little.
    pub fn new(class: ObjectClass, path: Path) -> Self {
        Self {
            class,
            size_m: class.nominal_size_m(),
            path,
            bob_m: 0.05,
        }
    }

    pub fn with_size(mut self, size_m: f32) -> Self {
        self.size_m = size_m;
        self
    }

    pub fn with_bob(mut self, bob_m: f32) -> Self {
        self.bob_m = bob_m;
        self
    }
}

/// Light and air: sun, sky and water colours, fog and overall brightness.
#[derive(Debug, Clone, PartialEq)]
pub struct Lighting {
    /// Sun direction: azimuth (degrees clockwise from north) and elevation (degrees).
    pub sun_azimuth_deg: f32,
    pub sun_elevation_deg: f32,
    /// Strength of the sun's specular glare on the water (0 for none).
    pub glare: f32,
    /// Sky colour at the horizon and at the zenith, BGR 0..255.
    pub sky_horizon_bgr: [f32; 3],
    pub sky_zenith_bgr: [f32; 3],
    /// Colour of deep water looked into, BGR 0..255.
    pub water_bgr: [f32; 3],
    /// Fog: the distance at which 63 % of the light is fog colour; `None` for clear air.
    pub fog_visibility_m: Option<f32>,
    pub fog_bgr: [f32; 3],
    /// Multiplies every colour at the end (dusk < 1).
    pub brightness: f32,
}

impl Lighting {
    /// A clear day with the sun ahead-right, low enough to glitter on the water.
    pub fn day() -> Self {
        Self {
            sun_azimuth_deg: 20.0,
            sun_elevation_deg: 18.0,
            glare: 1.0,
            sky_horizon_bgr: [225.0, 205.0, 185.0],
            sky_zenith_bgr: [200.0, 140.0, 80.0],
            water_bgr: [95.0, 65.0, 20.0],
            fog_visibility_m: None,
            fog_bgr: [200.0, 200.0, 200.0],
            brightness: 1.0,
        }
    }

    /// Grey fog: colours wash out with distance, low contrast everywhere.
    pub fn fog() -> Self {
        Self {
            glare: 0.2,
            fog_visibility_m: Some(22.0),
            fog_bgr: [188.0, 186.0, 182.0],
            sky_horizon_bgr: [190.0, 188.0, 185.0],
            sky_zenith_bgr: [175.0, 172.0, 168.0],
            ..Self::day()
        }
    }

    /// Dusk: dim, warm and low-contrast, the sun on the horizon.
    pub fn dusk() -> Self {
        Self {
            sun_azimuth_deg: -30.0,
            sun_elevation_deg: 3.0,
            glare: 0.6,
            sky_horizon_bgr: [120.0, 140.0, 200.0],
            sky_zenith_bgr: [110.0, 70.0, 50.0],
            water_bgr: [60.0, 40.0, 25.0],
            fog_visibility_m: Some(60.0),
            fog_bgr: [110.0, 110.0, 130.0],
            brightness: 0.45,
        }
    }
}

/// The waves: amplitude and dominant wavelength, and how fast they move.
#[derive(Debug, Clone, PartialEq)]
pub struct SeaState {
    /// Wave slope scale (0 is a mirror; 1 a moderate chop).
    pub roughness: f32,
    /// Dominant wavelength, metres.
    pub wavelength_m: f32,
    /// Direction the waves travel, degrees clockwise from north.
    pub direction_deg: f32,
}

impl Default for SeaState {
    fn default() -> Self {
        Self {
            roughness: 1.0,
            wavelength_m: 3.0,
            direction_deg: 60.0,
        }
    }
}

/// The intrinsics of the synthetic camera (a pinhole at the image centre).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Camera {
    pub width: i32,
    pub height: i32,
    pub focal_px: f32,
    pub fps: f32,
    /// Standard deviation of the per-pixel sensor noise, in 8-bit levels.
    pub noise_sigma: f32,
}

impl Default for Camera {
    fn default() -> Self {
        Self {
            width: DEFAULT_WIDTH,
            height: DEFAULT_HEIGHT,
            focal_px: DEFAULT_FOCAL_PX,
            fps: DEFAULT_FPS,
            noise_sigma: 3.0,
        }
    }
}

/// Everything the renderer needs besides the camera pose.
#[derive(Debug, Clone, PartialEq)]
pub struct Scene {
    /// Seeds every random choice (sensor noise); same seed, same bytes.
    pub seed: u64,
    pub camera: Camera,
    pub lighting: Lighting,
    pub sea: SeaState,
    /// Drawn far to near; occlusion follows from the distances.
    pub objects: Vec<SceneObject>,
}

impl Scene {
    /// An empty sea on a clear day.
    pub fn new(seed: u64) -> Self {
        Self {
            seed,
            camera: Camera::default(),
            lighting: Lighting::day(),
            sea: SeaState::default(),
            objects: Vec::new(),
        }
    }
}

/// Where the camera is and where it looks, in world coordinates.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CameraPose {
    /// Horizontal position of the camera, metres (the robot moving).
    pub x_m: f32,
    pub z_m: f32,
    /// Height of the camera above the sea surface, metres.
    pub height_m: f32,
    /// Heading, degrees clockwise from north (the robot turning right is positive).
    pub yaw_deg: f32,
    /// Degrees, positive looking up.
    pub pitch_deg: f32,
    /// Degrees, positive when the right side of the image goes down.
    pub roll_deg: f32,
}

impl Default for CameraPose {
    /// A camera 1.2 m above the water looking north, 9 degrees down.
    fn default() -> Self {
        Self {
            x_m: 0.0,
            z_m: 0.0,
            height_m: 1.2,
            yaw_deg: 0.0,
            pitch_deg: -9.0,
            roll_deg: 0.0,
        }
    }
}

/// The ground truth of one object in one rendered frame.
#[derive(Debug, Clone, PartialEq)]
pub struct ObjectTruth {
    /// Index of the object in [`Scene::objects`].
    pub object_index: usize,
    pub class: ObjectClass,
    /// The silhouette's bounding box clipped to the image (the whole silhouette,
    /// occluded parts included, as OTB annotates); `None` when none of it is in the
    /// image or it is behind the camera.
    pub bbox_in_image: Option<BBox>,
    /// Fraction (0..1) of the silhouette's pixels that are in the image and not
    /// covered by a nearer object.
    pub visible_fraction: f32,
    /// `visible_fraction >= VISIBLE_MIN_FRACTION`.
    pub visible: bool,
    /// Distance from the camera along the optical axis, metres.
    pub distance_m: f32,
}

/// Why a scene could not be rendered.
#[derive(Debug, thiserror::Error)]
pub enum RenderError {
    #[error("camera must have a positive size and focal length, got {width}x{height} f={focal_px}")]
    BadCamera {
        width: i32,
        height: i32,
        focal_px: f32,
    },
    #[error("opencv failed while rendering: {0}")]
    OpenCv(#[from] opencv::Error),
    #[error(transparent)]
    Frame(#[from] FrameError),
}

// ---------------------------------------------------------------------------
// Small vector maths (f32, no allocation)

#[derive(Debug, Clone, Copy)]
struct V3 {
    x: f32,
    y: f32,
    z: f32,
}

impl V3 {
    const fn new(x: f32, y: f32, z: f32) -> Self {
        Self { x, y, z }
    }
    fn dot(self, o: V3) -> f32 {
        self.x * o.x + self.y * o.y + self.z * o.z
    }
    fn add(self, o: V3) -> V3 {
        V3::new(self.x + o.x, self.y + o.y, self.z + o.z)
    }
    fn sub(self, o: V3) -> V3 {
        V3::new(self.x - o.x, self.y - o.y, self.z - o.z)
    }
    fn mul(self, s: f32) -> V3 {
        V3::new(self.x * s, self.y * s, self.z * s)
    }
    fn normalized(self) -> V3 {
        let n = self.dot(self).sqrt().max(1e-12);
        self.mul(1.0 / n)
    }
}

/// The camera's position and axes in world coordinates, plus intrinsics.
#[derive(Debug, Clone, Copy)]
struct View {
    eye: V3,
    forward: V3,
    right: V3,
    up: V3,
    /// Right and forward projected onto the sea plane (for flat objects).
    right_flat: V3,
    forward_flat: V3,
    cx: f32,
    cy: f32,
    f: f32,
}

impl View {
    fn new(camera: &Camera, pose: &CameraPose) -> Self {
        let (yaw, pitch, roll) = (
            pose.yaw_deg.to_radians(),
            pose.pitch_deg.to_radians(),
            pose.roll_deg.to_radians(),
        );
        let forward = V3::new(
            yaw.sin() * pitch.cos(),
            pitch.sin(),
            yaw.cos() * pitch.cos(),
        );
        let right0 = V3::new(yaw.cos(), 0.0, -yaw.sin());
        // up = forward x right0
        let up0 = V3::new(
            forward.y * right0.z - forward.z * right0.y,
            forward.z * right0.x - forward.x * right0.z,
            forward.x * right0.y - forward.y * right0.x,
        );
        let right = right0.mul(roll.cos()).sub(up0.mul(roll.sin()));
        let up = right0.mul(roll.sin()).add(up0.mul(roll.cos()));
        Self {
            eye: V3::new(pose.x_m, pose.height_m, pose.z_m),
            forward,
            right,
            up,
            right_flat: right0,
            forward_flat: V3::new(yaw.sin(), 0.0, yaw.cos()),
            cx: camera.width as f32 / 2.0,
            cy: camera.height as f32 / 2.0,
            f: camera.focal_px,
        }
    }

    /// Image position and depth (along the optical axis) of a world point.
    fn project(&self, p: V3) -> Option<(f32, f32, f32)> {
        let d = p.sub(self.eye);
        let zc = d.dot(self.forward);
        if zc < 0.3 {
            return None;
        }
        let xc = d.dot(self.right);
        let yc = -d.dot(self.up);
        Some((self.cx + self.f * xc / zc, self.cy + self.f * yc / zc, zc))
    }

    /// The (unnormalised, forward component 1) ray through an image position.
    fn ray(&self, px: f32, py: f32) -> V3 {
        self.forward
            .add(self.right.mul((px - self.cx) / self.f))
            .sub(self.up.mul((py - self.cy) / self.f))
    }
}

// ---------------------------------------------------------------------------
// Background: sky and sea, shaded per (subsampled) pixel

/// Directional wave components: (relative direction degrees, relative wavelength,
/// relative amplitude). Deep-water dispersion sets their speeds.
const WAVES: [(f32, f32, f32); 4] = [
    (0.0, 1.0, 1.0),
    (35.0, 0.61, 0.55),
    (-50.0, 0.37, 0.4),
    (80.0, 0.23, 0.3),
];

struct Shader<'a> {
    lighting: &'a Lighting,
    sun: V3,
    /// Per wave: (kx, kz, omega, slope amplitude).
    waves: [(f32, f32, f32, f32); 4],
    time_s: f32,
}

impl<'a> Shader<'a> {
    fn new(scene: &'a Scene, time_s: f32) -> Self {
        let l = &scene.lighting;
        let (az, el) = (
            l.sun_azimuth_deg.to_radians(),
            l.sun_elevation_deg.to_radians(),
        );
        let sun = V3::new(az.sin() * el.cos(), el.sin(), az.cos() * el.cos());
        let mut waves = [(0.0, 0.0, 0.0, 0.0); 4];
        for (slot, &(dir, rel_len, rel_amp)) in waves.iter_mut().zip(WAVES.iter()) {
            let theta = (scene.sea.direction_deg + dir).to_radians();
            let k = std::f32::consts::TAU / (scene.sea.wavelength_m.max(0.1) * rel_len);
            let omega = (9.81 * k).sqrt();
            *slot = (
                k * theta.sin(),
                k * theta.cos(),
                omega,
                0.12 * scene.sea.roughness * rel_amp,
            );
        }
        Self {
            lighting: l,
            sun,
            waves,
            time_s,
        }
    }

    fn sky(&self, dir: V3) -> [f32; 3] {
        let l = self.lighting;
        let elev = dir.y.max(0.0).sqrt().min(1.0);
        let c: [f32; 3] = std::array::from_fn(|i| {
            l.sky_horizon_bgr[i] + (l.sky_zenith_bgr[i] - l.sky_horizon_bgr[i]) * elev
        });
        // Glow around the sun.
        let s = dir.dot(self.sun).max(0.0).powi(64) * 120.0 * l.glare;
        [c[0] + s * 0.8, c[1] + s * 0.95, c[2] + s]
    }

    /// Colour and depth of a ray: depth 0 for the sky.
    fn shade(&self, dir: V3, eye: V3) -> ([f32; 3], f32) {
        let l = self.lighting;
        let unit = dir.normalized();
        if dir.y >= -1e-4 {
            let c = self.sky(unit);
            return (fogged(l, c, f32::INFINITY, true), 0.0);
        }
        let t = -eye.y / dir.y; // along dir, whose forward component is 1: t is depth
        let hit_x = eye.x + dir.x * t;
        let hit_z = eye.z + dir.z * t;
        // Wave slopes fade with distance (sub-pixel waves average out to a mirror).
        let fade = (-t / 60.0).exp();
        let (mut gx, mut gz) = (0.0, 0.0);
        for &(kx, kz, omega, amp) in &self.waves {
            let phase = kx * hit_x + kz * hit_z - omega * self.time_s;
            let c = phase.cos() * amp * fade;
            let k = (kx * kx + kz * kz).sqrt().max(1e-6);
            gx += c * kx / k;
            gz += c * kz / k;
        }
        let n = V3::new(-gx, 1.0, -gz).normalized();
        let cos_i = (-unit.dot(n)).clamp(0.0, 1.0);
        let fresnel = 0.02 + 0.98 * (1.0 - cos_i).powi(5);
        let refl = unit.sub(n.mul(2.0 * unit.dot(n)));
        let sky = self.sky(V3::new(refl.x, refl.y.abs(), refl.z));
        let spec = refl.dot(self.sun).max(0.0).powi(400) * 450.0 * l.glare;
        let mut c = [0.0; 3];
        for i in 0..3 {
            c[i] = l.water_bgr[i] * (1.0 - fresnel) + sky[i] * fresnel + spec;
        }
        (fogged(l, c, t, false), t)
    }
}

/// Blends a colour toward the fog colour by distance and applies the brightness.
fn fogged(l: &Lighting, c: [f32; 3], distance_m: f32, sky: bool) -> [f32; 3] {
    let a = match l.fog_visibility_m {
        Some(v) if sky => 1.0 - (-200.0 / v.max(1.0)).exp(),
        Some(v) => 1.0 - (-distance_m / v.max(1.0)).exp(),
        None => 0.0,
    };
    let mut out = [0.0; 3];
    for i in 0..3 {
        out[i] = (c[i] * (1.0 - a) + l.fog_bgr[i] * a) * l.brightness;
    }
    out
}

fn render_background(scene: &Scene, view: &View, time_s: f32) -> Result<(Mat, Mat), RenderError> {
    let cam = &scene.camera;
    let (w, h) = (
        (cam.width + BACKGROUND_SUBSAMPLE - 1) / BACKGROUND_SUBSAMPLE,
        (cam.height + BACKGROUND_SUBSAMPLE - 1) / BACKGROUND_SUBSAMPLE,
    );
    let mut color = Mat::new_rows_cols_with_default(h, w, CV_8UC3, Scalar::all(0.0))?;
    let mut depth = Mat::new_rows_cols_with_default(h, w, CV_16UC1, Scalar::all(0.0))?;
    let shader = Shader::new(scene, time_s);
    let s = BACKGROUND_SUBSAMPLE as f32;
    {
        let cbytes = color.data_bytes_mut()?;
        let dvals = depth.data_typed_mut::<u16>()?;
        for row in 0..h {
            for col in 0..w {
                let px = (col as f32 + 0.5) * s - 0.5;
                let py = (row as f32 + 0.5) * s - 0.5;
                let (c, d) = shader.shade(view.ray(px, py), view.eye);
                let i = (row * w + col) as usize;
                for k in 0..3 {
                    cbytes[i * 3 + k] = c[k].clamp(0.0, 255.0) as u8;
                }
                dvals[i] = if d > 0.0 {
                    (d * 1000.0).min(65535.0) as u16
                } else {
                    0
                };
            }
        }
    }
    let size = Size::new(cam.width, cam.height);
    let mut color_full = Mat::default();
    imgproc::resize(
        &color,
        &mut color_full,
        size,
        0.0,
        0.0,
        imgproc::INTER_LINEAR,
    )?;
    let mut depth_full = Mat::default();
    imgproc::resize(
        &depth,
        &mut depth_full,
        size,
        0.0,
        0.0,
        imgproc::INTER_NEAREST,
    )?;
    Ok((color_full, depth_full))
}

// ---------------------------------------------------------------------------
// Objects: polygons in object coordinates, projected through the camera

/// A coloured polygon of an object, in object coordinates: `u` metres to the right
/// (or along the sea for flat objects), `v` metres up (or away for flat objects).
struct Part {
    points: Vec<(f32, f32)>,
    bgr: [f32; 3],
}

fn ellipse_points(
    cu: f32,
    cv: f32,
    ru: f32,
    rv: f32,
    from: f32,
    to: f32,
    n: usize,
) -> Vec<(f32, f32)> {
    (0..=n)
        .map(|i| {
            let a = from + (to - from) * i as f32 / n as f32;
            (cu + ru * a.cos(), cv + rv * a.sin())
        })
        .collect()
}

fn rect_points(u0: f32, v0: f32, u1: f32, v1: f32) -> Vec<(f32, f32)> {
    vec![(u0, v0), (u1, v0), (u1, v1), (u0, v1)]
}

/// Whether the class lies flat on the water (drawn on the sea plane).
fn is_flat(class: ObjectClass) -> bool {
    matches!(
        class,
        ObjectClass::Foam | ObjectClass::Glare | ObjectClass::DarkBlob
    )
}

/// The shape of an object of width `w` metres, in object coordinates.
fn parts(class: ObjectClass, w: f32) -> Vec<Part> {
    use std::f32::consts::{PI, TAU};
    let s = w / class.nominal_size_m();
    match class {
        ObjectClass::LifeRing => {
            // A ring tilted towards the camera by the waves: an annulus, 8 sectors
            // alternating orange and white.
            let (ru, rv) = (w / 2.0, w / 2.0 * 0.55);
            let inner = 0.58;
            (0..8)
                .map(|k| {
                    let (a0, a1) = (k as f32 * TAU / 8.0, (k + 1) as f32 * TAU / 8.0);
                    let mut pts = ellipse_points(0.0, rv, ru, rv, a0, a1, 6);
                    let mut inner_pts = ellipse_points(0.0, rv, ru * inner, rv * inner, a0, a1, 6);
                    inner_pts.reverse();
                    pts.extend(inner_pts);
                    let bgr = if k % 2 == 0 {
                        [20.0, 95.0, 250.0]
                    } else {
                        [235.0, 235.0, 235.0]
                    };
                    Part { points: pts, bgr }
                })
                .collect()
        }
        ObjectClass::Person => vec![
            // shoulders in a red life jacket, then the head
            Part {
                points: ellipse_points(0.0, 0.08 * s, 0.25 * s, 0.13 * s, 0.0, TAU, 20),
                bgr: [40.0, 40.0, 200.0],
            },
            Part {
                points: ellipse_points(0.0, 0.3 * s, 0.1 * s, 0.12 * s, 0.0, TAU, 16),
                bgr: [120.0, 155.0, 205.0],
            },
            Part {
                points: ellipse_points(0.0, 0.36 * s, 0.1 * s, 0.06 * s, 0.0, PI, 8),
                bgr: [30.0, 40.0, 60.0],
            },
        ],
        ObjectClass::Buoy => vec![
            Part {
                points: vec![
                    (-0.3 * s, 0.0),
                    (0.3 * s, 0.0),
                    (0.18 * s, 0.6 * s),
                    (-0.18 * s, 0.6 * s),
                ],
                bgr: [10.0, 215.0, 245.0],
            },
            Part {
                points: rect_points(-0.03 * s, 0.6 * s, 0.03 * s, 0.8 * s),
                bgr: [40.0, 40.0, 40.0],
            },
            Part {
                points: ellipse_points(0.0, 0.86 * s, 0.08 * s, 0.08 * s, 0.0, TAU, 12),
                bgr: [10.0, 200.0, 235.0],
            },
        ],
        ObjectClass::Boat => vec![
            Part {
                points: vec![
                    (-2.0 * s, 0.8 * s),
                    (2.0 * s, 0.8 * s),
                    (1.6 * s, 0.0),
                    (-1.8 * s, 0.0),
                ],
                bgr: [240.0, 240.0, 236.0],
            },
            Part {
                points: rect_points(-1.9 * s, 0.0, 1.7 * s, 0.15 * s),
                bgr: [60.0, 30.0, 20.0],
            },
            Part {
                points: rect_points(-0.9 * s, 0.8 * s, 0.6 * s, 1.5 * s),
                bgr: [150.0, 120.0, 110.0],
            },
            Part {
                points: rect_points(-0.7 * s, 1.1 * s, 0.4 * s, 1.35 * s),
                bgr: [60.0, 50.0, 40.0],
            },
        ],
        ObjectClass::Debris => vec![Part {
            points: vec![
                (-0.6 * s, 0.0),
                (-0.45 * s, 0.17 * s),
                (-0.1 * s, 0.2 * s),
                (0.2 * s, 0.14 * s),
                (0.6 * s, 0.19 * s),
                (0.55 * s, 0.0),
            ],
            bgr: [45.0, 75.0, 110.0],
        }],
        ObjectClass::WaveCrest => {
            // A steep wave face with a foam line on top.
            let n = 16;
            let mut face: Vec<(f32, f32)> = (0..=n)
                .map(|i| {
                    let u = -w / 2.0 + w * i as f32 / n as f32;
                    (
                        u,
                        0.45 * s * (1.0 - (2.0 * u / w).powi(2)).max(0.0).sqrt() + 0.05 * s,
                    )
                })
                .collect();
            let foam: Vec<(f32, f32)> = face
                .iter()
                .map(|&(u, v)| (u, v + 0.06 * s))
                .chain(face.iter().rev().map(|&(u, v)| (u, v - 0.04 * s)))
                .collect();
            face.push((w / 2.0, -0.05 * s));
            face.push((-w / 2.0, -0.05 * s));
            vec![
                Part {
                    points: face,
                    bgr: [105.0, 75.0, 30.0],
                },
                Part {
                    points: foam,
                    bgr: [225.0, 230.0, 230.0],
                },
            ]
        }
        ObjectClass::Foam => vec![Part {
            points: (0..14)
                .map(|i| {
                    let a = i as f32 * TAU / 14.0;
                    let r = 1.0 + 0.25 * (3.0 * a).sin();
                    (0.75 * s * r * a.cos(), 0.45 * s * r * a.sin())
                })
                .collect(),
            bgr: [215.0, 220.0, 220.0],
        }],
        ObjectClass::Glare => {
            vec![Part {
                points: ellipse_points(0.0, 0.0, 0.4 * s, 0.25 * s, 0.0, TAU, 16),
                bgr: [235.0, 250.0, 255.0],
            }]
        }
        ObjectClass::DarkBlob => {
            vec![Part {
                points: ellipse_points(0.0, 0.0, 0.4 * s, 0.3 * s, 0.0, TAU, 16),
                bgr: [35.0, 35.0, 30.0],
            }]
        }
    }
}

/// An object placed in the image for one frame.
struct Placed {
    object_index: usize,
    class: ObjectClass,
    distance_m: f32,
    /// Polygons in image pixels with their (fogged) colours.
    polygons: Vec<Polygon>,
}

/// A polygon's vertices in image pixels and its BGR colour.
type Polygon = (Vec<(f32, f32)>, [f32; 3]);

fn place(scene: &Scene, view: &View, frame_index: u32, object_index: usize) -> Option<Placed> {
    let obj = &scene.objects[object_index];
    // Written so that NaN is refused too.
    #[allow(clippy::neg_cmp_op_on_partial_ord)]
    if !(obj.size_m > 0.0) {
        return None;
    }
    let (x, z) = obj.path.at(frame_index as f32);
    let time_s = frame_index as f32 / scene.camera.fps.max(1.0);
    let bob = obj.bob_m * (TAU_BOB * time_s + object_index as f32 * 1.7).sin();
    let base = V3::new(x, bob, z);
    let (_, _, distance_m) = view.project(base.add(V3::new(0.0, 0.01, 0.0)))?;
    let flat = is_flat(obj.class);
    let mut polygons = Vec::new();
    for part in parts(obj.class, obj.size_m) {
        let mut pts = Vec::with_capacity(part.points.len());
        for &(u, v) in &part.points {
            let p = if flat {
                base.add(view.right_flat.mul(u))
                    .add(view.forward_flat.mul(v))
            } else {
                base.add(view.right_flat.mul(u)).add(V3::new(0.0, v, 0.0))
            };
            let (px, py, _) = view.project(p)?;
            pts.push((px, py));
        }
        polygons.push((pts, fogged(&scene.lighting, part.bgr, distance_m, false)));
    }
    Some(Placed {
        object_index,
        class: obj.class,
        distance_m,
        polygons,
    })
}

/// Bobbing angular frequency, radians per second (a 2.5 s swell).
const TAU_BOB: f32 = std::f32::consts::TAU / 2.5;

/// Fixed-point shift for sub-pixel polygon vertices.
const SHIFT: i32 = 4;

/// Vertices in fixed point relative to `(dx, dy)`. Boxes use pixel corners (pixel
/// `i` spans `[i, i + 1)`), OpenCV draws with integer coordinates at pixel centres:
/// hence the half-pixel shift.
fn to_contour(points: &[(f32, f32)], dx: f32, dy: f32) -> Vector<Point> {
    let scale = (1 << SHIFT) as f32;
    let (dx, dy) = (dx + 0.5, dy + 0.5);
    points
        .iter()
        .map(|&(x, y)| {
            Point::new(
                ((x - dx) * scale).round() as i32,
                ((y - dy) * scale).round() as i32,
            )
        })
        .collect()
}

fn bounds(polygons: &[Polygon]) -> (f32, f32, f32, f32) {
    let (mut x0, mut y0, mut x1, mut y1) = (f32::MAX, f32::MAX, f32::MIN, f32::MIN);
    for (pts, _) in polygons {
        for &(x, y) in pts {
            x0 = x0.min(x);
            y0 = y0.min(y);
            x1 = x1.max(x);
            y1 = y1.max(y);
        }
    }
    (x0, y0, x1, y1)
}

/// Largest silhouette canvas drawn for visibility counting, pixels per side.
const MAX_CANVAS: f32 = 4096.0;

/// Renders one frame of the scene from the given pose.
///
/// Returns the frame (BGR colour and depth in millimetres, `frame_seq` = the index,
/// `captured_at_us` from the camera's frame rate) and one [`ObjectTruth`] per object
/// of the scene, in the scene's order.
pub fn render(
    scene: &Scene,
    pose: &CameraPose,
    frame_index: u32,
) -> Result<(Frame, Vec<ObjectTruth>), RenderError> {
    let cam = &scene.camera;
    // `!(focal > 0)` refuses NaN too.
    #[allow(clippy::neg_cmp_op_on_partial_ord)]
    if cam.width <= 0
        || cam.height <= 0
        || !(cam.focal_px > 0.0)
        || cam.width > 8192
        || cam.height > 8192
    {
        return Err(RenderError::BadCamera {
            width: cam.width,
            height: cam.height,
            focal_px: cam.focal_px,
        });
    }
    let view = View::new(cam, pose);
    let time_s = frame_index as f32 / cam.fps.max(1.0);
    let (mut color, mut depth) = render_background(scene, &view, time_s)?;

    let mut placed: Vec<Placed> = (0..scene.objects.len())
        .filter_map(|i| place(scene, &view, frame_index, i))
        .collect();
    // Flat objects lie on the water: everything standing is in front of them.
    placed.sort_by(|a, b| {
        let key = |p: &Placed| (!is_flat(p.class), -p.distance_m);
        key(a)
            .partial_cmp(&key(b))
            .unwrap_or(std::cmp::Ordering::Equal)
    });

    // Colour and depth, far to near.
    for p in &placed {
        let depth_mm = Scalar::all(f64::from((p.distance_m * 1000.0).min(65535.0)));
        for (pts, bgr) in &p.polygons {
            let contours: Vector<Vector<Point>> =
                std::iter::once(to_contour(pts, 0.0, 0.0)).collect();
            let colour = Scalar::new(f64::from(bgr[0]), f64::from(bgr[1]), f64::from(bgr[2]), 0.0);
            imgproc::fill_poly(
                &mut color,
                &contours,
                colour,
                imgproc::LINE_AA,
                SHIFT,
                Point::new(0, 0),
            )?;
            if !is_flat(p.class) {
                imgproc::fill_poly(
                    &mut depth,
                    &contours,
                    depth_mm,
                    imgproc::LINE_8,
                    SHIFT,
                    Point::new(0, 0),
                )?;
            }
        }
    }

    // Ground truth, near to far: count each silhouette's pixels not yet covered.
    let mut truths: Vec<ObjectTruth> = (0..scene.objects.len())
        .map(|i| ObjectTruth {
            object_index: i,
            class: scene.objects[i].class,
            bbox_in_image: None,
            visible_fraction: 0.0,
            visible: false,
            distance_m: f32::INFINITY,
        })
        .collect();
    let mut covered =
        Mat::new_rows_cols_with_default(cam.height, cam.width, CV_8UC1, Scalar::all(0.0))?;
    let image_rect = Rect::new(0, 0, cam.width, cam.height);
    for p in placed.iter().rev() {
        let truth = &mut truths[p.object_index];
        truth.distance_m = p.distance_m;
        let (x0, y0, x1, y1) = bounds(&p.polygons);
        let full = BBox::new(x0, y0, x1 - x0, y1 - y0);
        truth.bbox_in_image = full.clip(cam.width as f32, cam.height as f32);
        if x1 - x0 > MAX_CANVAS || y1 - y0 > MAX_CANVAS || truth.bbox_in_image.is_none() {
            continue;
        }
        let (ox, oy) = (x0.floor(), y0.floor());
        let canvas_size = Size::new((x1.ceil() - ox) as i32 + 1, (y1.ceil() - oy) as i32 + 1);
        let mut silhouette = Mat::new_size_with_default(canvas_size, CV_8UC1, Scalar::all(0.0))?;
        for (pts, _) in &p.polygons {
            let contours: Vector<Vector<Point>> =
                std::iter::once(to_contour(pts, ox, oy)).collect();
            imgproc::fill_poly(
                &mut silhouette,
                &contours,
                Scalar::all(255.0),
                imgproc::LINE_8,
                SHIFT,
                Point::new(0, 0),
            )?;
        }
        let total = core::count_non_zero(&silhouette)?;
        let canvas_in_image =
            Rect::new(ox as i32, oy as i32, canvas_size.width, canvas_size.height) & image_rect;
        if total == 0 || canvas_in_image.width <= 0 || canvas_in_image.height <= 0 {
            continue;
        }
        let local = Rect::new(
            canvas_in_image.x - ox as i32,
            canvas_in_image.y - oy as i32,
            canvas_in_image.width,
            canvas_in_image.height,
        );
        let sil_roi = Mat::roi(&silhouette, local)?;
        let mut cov_roi = Mat::roi_mut(&mut covered, canvas_in_image)?;
        let mut free = Mat::default();
        core::bitwise_not(&cov_roi, &mut free, &core::no_array())?;
        let mut uncovered = Mat::default();
        core::bitwise_and(&sil_roi, &free, &mut uncovered, &core::no_array())?;
        let seen = core::count_non_zero(&uncovered)?;
        if !is_flat(p.class) {
            let mut merged = Mat::default();
            core::bitwise_or(&cov_roi, &sil_roi, &mut merged, &core::no_array())?;
            merged.copy_to(&mut cov_roi)?;
        }
        truth.visible_fraction = seen as f32 / total as f32;
        truth.visible = truth.visible_fraction >= VISIBLE_MIN_FRACTION;
    }

    add_noise(scene, frame_index, &mut color)?;
    let captured_at_us = (f64::from(frame_index) * 1e6 / f64::from(cam.fps.max(1.0))) as u64;
    let frame = Frame::new(color, Some(depth), u64::from(frame_index), captured_at_us)?;
    Ok((frame, truths))
}

/// Adds seeded Gaussian sensor noise.
fn add_noise(scene: &Scene, frame_index: u32, color: &mut Mat) -> Result<(), RenderError> {
    if scene.camera.noise_sigma <= 0.0 {
        return Ok(());
    }
    let state = splitmix64(scene.seed ^ splitmix64(u64::from(frame_index) + 1)) | 1;
    let mut rng = core::RNG::new(state)?;
    let mut noise =
        Mat::new_rows_cols_with_default(color.rows(), color.cols(), CV_16SC3, Scalar::all(0.0))?;
    rng.fill(
        &mut noise,
        core::RNG_NORMAL,
        &Scalar::all(0.0),
        &Scalar::all(f64::from(scene.camera.noise_sigma)),
        false,
    )?;
    let mut out = Mat::default();
    core::add(&*color, &noise, &mut out, &core::no_array(), CV_8UC3)?;
    *color = out;
    Ok(())
}

/// A 64-bit mixing function (Steele, Lea, Flood: SplitMix64): seeds from indices.
pub fn splitmix64(x: u64) -> u64 {
    let mut z = x.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

#[cfg(test)]
mod tests;
