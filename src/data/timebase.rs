//! The 15 fps time base (SPEC.md "Time base and image space").

/// Steps per second of the forecasting time base.
pub const STEP_FPS: f64 = 15.0;
/// Working image size.
pub const WORK_W: u32 = 1280;
pub const WORK_H: u32 = 720;

/// Which source frame becomes each 15 fps step. A 30 fps source keeps its
/// even frames (frame f is step f/2); any other rate keeps, for step k, the
/// source frame nearest to time k/15 s (ties to the earlier frame).
/// The source frame (0-based) kept for step `k` of a `target_fps` time base:
/// the frame nearest to time k / target_fps, halves rounded down (to the
/// earlier frame). An integer rate ratio keeps every r-th frame exactly (30 ->
/// 15 fps: frame 2k). The one rule for the tracker, the sample builder and the
/// forecaster, so they all see the same frames.
pub fn frame_of_step(k: u64, source_fps: f64, target_fps: f64) -> u64 {
    let exact = k as f64 * source_fps / target_fps;
    let lower = exact.floor();
    if exact - lower > 0.5 + 1e-9 {
        lower as u64 + 1
    } else {
        lower as u64
    }
}

#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TimeBase {
    pub source_fps: f64,
}

impl TimeBase {
    pub fn new(source_fps: f64) -> Option<Self> {
        (source_fps.is_finite() && source_fps > 0.0).then_some(TimeBase { source_fps })
    }

    /// Source frame (0-based) of step `k`.
    pub fn frame_of_step(&self, k: u64) -> u64 {
        frame_of_step(k, self.source_fps, STEP_FPS)
    }

    /// The steps whose chosen frame is `frame`: none when it is dropped,
    /// several when the source is slower than 15 fps and the frame repeats.
    /// Frame f is kept for the steps whose exact source position lies in
    /// (f - 1/2, f + 1/2], so the candidates span (f +- 1/2) * 15 / rate
    /// (one step of margin for rounding), however slow the source.
    pub fn steps_of_frame(&self, frame: u64) -> Vec<u64> {
        let per_frame = STEP_FPS / self.source_fps;
        let lo = ((frame as f64 - 0.5) * per_frame).floor() - 1.0;
        let hi = ((frame as f64 + 0.5) * per_frame).ceil() + 1.0;
        (lo.max(0.0) as u64..=hi.max(0.0) as u64)
            .filter(|&k| self.frame_of_step(k) == frame)
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn thirty_fps_keeps_even_frames() {
        let tb = TimeBase::new(30.0).unwrap();
        assert_eq!(tb.frame_of_step(0), 0);
        assert_eq!(tb.frame_of_step(7), 14);
        assert_eq!(tb.steps_of_frame(14), [7]);
        assert!(tb.steps_of_frame(15).is_empty());
    }

    #[test]
    fn other_rates_take_the_nearest_frame() {
        let tb = TimeBase::new(25.0).unwrap();
        // t = k/15 s; frame = round(k * 25 / 15).
        let frames: Vec<u64> = (0..7).map(|k| tb.frame_of_step(k)).collect();
        assert_eq!(frames, [0, 2, 3, 5, 7, 8, 10]);
        for (k, f) in frames.iter().enumerate() {
            assert_eq!(tb.steps_of_frame(*f), [k as u64]);
        }
        assert!(tb.steps_of_frame(1).is_empty());
        let tb = TimeBase::new(15.0).unwrap();
        assert_eq!(tb.frame_of_step(9), 9);
        let tb = TimeBase::new(10.0).unwrap();
        // Slower than 15 fps: frames repeat; ties go to the earlier frame.
        assert_eq!(
            (0..4).map(|k| tb.frame_of_step(k)).collect::<Vec<_>>(),
            [0, 1, 1, 2]
        );
        assert_eq!(tb.steps_of_frame(1), [1, 2]);
        assert!(TimeBase::new(0.0).is_none() && TimeBase::new(f64::NAN).is_none());
    }

    #[test]
    fn every_step_has_a_frame_at_any_rate() {
        // Between the first and the last frame every step exists exactly
        // once, whatever the rate; slower than 15 fps, frames repeat.
        for fps in [1.0, 2.0, 7.5, 10.0, 15.0, 24.0, 25.0, 29.97, 30.0, 60.0] {
            let tb = TimeBase::new(fps).unwrap();
            let frames = 40u64;
            let steps: Vec<u64> = (0..frames).flat_map(|f| tb.steps_of_frame(f)).collect();
            let end = *steps.last().unwrap();
            assert_eq!(steps, (0..=end).collect::<Vec<_>>(), "{fps} fps");
            for k in 0..=end {
                let f = tb.frame_of_step(k);
                assert!(tb.steps_of_frame(f).contains(&k), "{fps} fps step {k}");
            }
            // The frame of a step is the one nearest its time.
            for k in 0..=end {
                let t = k as f64 / STEP_FPS;
                let f = tb.frame_of_step(k) as f64;
                assert!(
                    (f / fps - t).abs() <= 0.5 / fps + 1e-9,
                    "{fps} fps step {k}"
                );
            }
        }
        // 2 fps: each frame covers 7 or 8 steps.
        let tb = TimeBase::new(2.0).unwrap();
        assert_eq!(tb.steps_of_frame(0), (0..=3).collect::<Vec<_>>());
        assert_eq!(tb.steps_of_frame(1), (4..=11).collect::<Vec<_>>());
        assert_eq!(tb.steps_of_frame(2), (12..=18).collect::<Vec<_>>());
    }

    #[test]
    fn ties_go_to_the_earlier_frame() {
        // 22.5 fps: every odd step falls half-way between two frames.
        let tb = TimeBase::new(22.5).unwrap();
        let frames: Vec<u64> = (0..5).map(|k| tb.frame_of_step(k)).collect();
        assert_eq!(frames, [0, 1, 3, 4, 6]);
    }
}
