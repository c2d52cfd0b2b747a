use glam::Vec2;

/// Past centroids a sample sees: `L[t-9..=t]`.
pub const PAST: usize = 10;
/// Future centroids a sample forecasts: `L[t+1..=t+15]`.
pub const FUTURE: usize = 15;
/// Consecutive steps a sample needs.
pub const WINDOW: usize = PAST + FUTURE;
/// Length of the model output `C` and of the target `E`.
pub const CORRECTION_DIM: usize = 2 * FUTURE;

/// A box `[x1, y1, x2, y2]` in pixels (top-left, bottom-right).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct BBox {
    pub x1: f32,
    pub y1: f32,
    pub x2: f32,
    pub y2: f32,
}

impl BBox {
    pub const fn new(x1: f32, y1: f32, x2: f32, y2: f32) -> Self {
        BBox { x1, y1, x2, y2 }
    }

    /// From MOTChallenge's top-left corner plus width and height.
    pub fn from_xywh(x: f32, y: f32, w: f32, h: f32) -> Self {
        BBox::new(x, y, x + w, y + h)
    }

    /// Top-left corner, width, height (MOTChallenge order).
    pub fn to_xywh(&self) -> [f32; 4] {
        [self.x1, self.y1, self.width(), self.height()]
    }

    pub fn width(&self) -> f32 {
        self.x2 - self.x1
    }

    pub fn height(&self) -> f32 {
        self.y2 - self.y1
    }

    /// `L = ((x1+x2)/2, (y1+y2)/2)`.
    pub fn centroid(&self) -> Vec2 {
        Vec2::new((self.x1 + self.x2) * 0.5, (self.y1 + self.y2) * 0.5)
    }

    /// The box with x scaled by `sx` and y by `sy`. The product is taken in
    /// f64 so that 1920 -> 1280 (2/3) rounds once, not twice.
    pub fn scaled(&self, sx: f64, sy: f64) -> Self {
        let s = |v: f32, f: f64| (v as f64 * f) as f32;
        BBox::new(
            s(self.x1, sx),
            s(self.y1, sy),
            s(self.x2, sx),
            s(self.y2, sy),
        )
    }

    pub fn is_finite(&self) -> bool {
        self.x1.is_finite() && self.y1.is_finite() && self.x2.is_finite() && self.y2.is_finite()
    }
}

/// One box of a track at one source frame, with the annotation flags.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TrackBox {
    /// 0-based frame index in the source video.
    pub frame: u32,
    pub bbox: BBox,
    pub occluded: bool,
    /// CVAT's "the object has left the frame" marker; such boxes carry no
    /// position.
    pub outside: bool,
}

/// One object over time, in source frames and source pixels.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Track {
    /// The dataset's id (JAAD `0_1_3b`, a MOTChallenge number as text).
    pub id: String,
    /// `pedestrian`, `ped`, `people` in JAAD.
    pub label: String,
    /// Sorted by frame, at most one box per frame.
    pub boxes: Vec<TrackBox>,
}

/// One forecasting problem: a pedestrian at step t with 10 past and 15
/// future centroids, at 15 fps in 1280x720 pixels.
#[derive(Clone, Debug, PartialEq)]
pub struct Sample {
    /// Index of the video in the caller's list (not the JAAD number).
    pub video: u32,
    /// Index of the track in its video's track list.
    pub track: u32,
    /// The current step t at 15 fps.
    pub step: u32,
    /// The source frame that step t was taken from.
    pub frame: u32,
    /// Boxes at steps t-9..=t (the flow crops need them).
    pub boxes: [BBox; PAST],
    /// `L[t-9..=t]`.
    pub past: [Vec2; PAST],
    /// `L[t+1..=t+15]`.
    pub future: [Vec2; FUTURE],
}

impl Sample {
    /// `L[t]`.
    pub fn current(&self) -> Vec2 {
        self.past[PAST - 1]
    }
}

/// One pedestrian's forecast at one step.
#[derive(Clone, Debug, PartialEq)]
pub struct Forecast {
    pub id: i64,
    pub step: u64,
    pub bbox: BBox,
    /// `L[t-9..=t]`.
    pub past: [Vec2; PAST],
    pub cv: [Vec2; FUTURE],
    pub ca: [Vec2; FUTURE],
    /// With a model and its m consecutive flows (or, RGB, a crop now).
    pub dtp: Option<[Vec2; FUTURE]>,
    /// With an FPL model and its streams' inputs (`pipeline::fpl`).
    pub fpl: Option<[Vec2; FUTURE]>,
}
