//! Flow to colour with the Middlebury colour wheel (Baker et al. 2011): hue
//! is the direction, saturation the magnitude relative to `max_magnitude`
//! (the field's largest finite magnitude by default); white is no motion.

use image::RgbImage;

use super::FlowField;

fn colour_wheel() -> Vec<[f32; 3]> {
    // Segment lengths red-yellow, yellow-green, green-cyan, cyan-blue,
    // blue-magenta, magenta-red.
    let segs = [(15, 0), (6, 1), (4, 2), (11, 3), (13, 4), (6, 5)];
    let mut wheel = Vec::with_capacity(55);
    for (n, s) in segs {
        for i in 0..n {
            let t = i as f32 / n as f32;
            wheel.push(match s {
                0 => [1.0, t, 0.0],
                1 => [1.0 - t, 1.0, 0.0],
                2 => [0.0, 1.0, t],
                3 => [0.0, 1.0 - t, 1.0],
                4 => [t, 0.0, 1.0],
                _ => [1.0, 0.0, 1.0 - t],
            });
        }
    }
    wheel
}

pub fn flow_to_rgb(flow: &FlowField, max_magnitude: Option<f32>) -> RgbImage {
    let wheel = colour_wheel();
    let n = wheel.len();
    let max = max_magnitude.unwrap_or_else(|| {
        flow.data
            .chunks_exact(2)
            .map(|p| p[0].hypot(p[1]))
            .filter(|m| m.is_finite())
            .fold(0.0, f32::max)
    });
    let max = if max > 0.0 { max } else { 1.0 };
    let mut img = RgbImage::new(flow.width as u32, flow.height as u32);
    for (px, uv) in img.pixels_mut().zip(flow.data.chunks_exact(2)) {
        let (u, v) = (uv[0], uv[1]);
        if !u.is_finite() || !v.is_finite() {
            px.0 = [0, 0, 0];
            continue;
        }
        let (u, v) = (u / max, v / max);
        let rad = u.hypot(v);
        let a = (-v).atan2(-u) / std::f32::consts::PI;
        let fk = (a + 1.0) / 2.0 * (n - 1) as f32;
        let k0 = (fk.floor() as usize).min(n - 1);
        let k1 = (k0 + 1) % n;
        let f = fk - k0 as f32;
        for (c, out) in px.0.iter_mut().enumerate() {
            let col = (1.0 - f) * wheel[k0][c] + f * wheel[k1][c];
            let col = if rad <= 1.0 {
                1.0 - rad * (1.0 - col)
            } else {
                col * 0.75
            };
            *out = (255.0 * col).clamp(0.0, 255.0) as u8;
        }
    }
    img
}
