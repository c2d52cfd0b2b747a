//! Middlebury .flo reading and writing, its errors, and the colour-wheel
//! visualisation.

use std::path::PathBuf;

use dtp::data::flo::{decode_flo, encode_flo, flow_to_rgb, read_flo, write_flo, MAGIC};
use dtp::Tensor;

fn tmp(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("dtp-flo-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir.join(name)
}

fn header(w: i32, h: i32) -> Vec<u8> {
    let mut b = MAGIC.to_le_bytes().to_vec();
    b.extend_from_slice(&w.to_le_bytes());
    b.extend_from_slice(&h.to_le_bytes());
    b
}

#[test]
fn round_trip_and_layout() {
    let flow = Tensor::random(&[2, 5, 7], 3, -10.0, 10.0);
    let p = tmp("rt.flo");
    write_flo(&p, &flow).unwrap();
    let bytes = std::fs::read(&p).unwrap();
    assert_eq!(&bytes[..4], b"PIEH");
    assert_eq!(bytes.len(), 12 + 5 * 7 * 8);
    // Interleaved u, v: the second float of the data is v at (0, 0).
    let v00 = f32::from_le_bytes(bytes[16..20].try_into().unwrap());
    assert_eq!(v00, flow.data()[35]);
    assert_eq!(read_flo(&p).unwrap(), flow);
}

fn decode_err(bytes: &[u8]) -> String {
    decode_flo(std::path::Path::new("bad.flo"), bytes)
        .unwrap_err()
        .to_string()
}

#[test]
fn bad_files_are_named_errors() {
    let mut wrong = header(2, 2);
    wrong[0] ^= 1;
    wrong.extend_from_slice(&[0u8; 32]);
    let e = decode_err(&wrong);
    assert!(
        e.contains("bad.flo") && e.contains("not a Middlebury .flo"),
        "{e}"
    );
    for (w, h) in [(0, 4), (4, -1), (1 << 20, 2)] {
        let e = decode_err(&header(w, h));
        assert!(e.contains("impossible .flo size"), "{w}x{h}: {e}");
    }
    let mut short = header(3, 2);
    short.extend_from_slice(&[0u8; 40]);
    let e = decode_err(&short);
    assert!(
        e.contains("truncated") && e.contains("needs 60 bytes"),
        "{e}"
    );
    let mut long = header(1, 1);
    long.extend_from_slice(&[0u8; 9]);
    assert!(decode_err(&long).contains("oversized"));
    assert!(decode_err(&[1, 2, 3]).contains("truncated"));
    let e = read_flo(tmp("absent.flo")).unwrap_err().to_string();
    assert!(e.contains("absent.flo"), "{e}");
    assert!(encode_flo(&Tensor::zeros(&[3, 2, 2])).is_err());
}

#[test]
fn colour_wheel() {
    // Right, down, left, up, none, unknown; the largest vectors have length 4.
    let (u, v) = (
        [4.0, 0.0, -4.0, 0.0, 0.0, f32::NAN],
        [0.0, 4.0, 0.0, -4.0, 0.0, 0.0],
    );
    let flow = Tensor::new(vec![2, 1, 6], [u, v].concat()).unwrap();
    let img = flow_to_rgb(&flow).unwrap();
    let px = |x: u32| img.get_pixel(x, 0).0;
    let [r, g, b] = px(0);
    assert!(r == 255 && g < 10 && b < 60, "right is red: {:?}", px(0));
    let [r, g, b] = px(1);
    assert!(
        r > 200 && g > 150 && b < 30,
        "down is yellow-orange: {:?}",
        px(1)
    );
    let [r, g, b] = px(2);
    assert!(r < 10 && g > 180 && b == 255, "left is cyan: {:?}", px(2));
    let [r, g, b] = px(3);
    assert!(b == 255 && r > g, "up is blue-violet: {:?}", px(3));
    assert_eq!(px(4), [255, 255, 255], "no motion is white");
    assert_eq!(px(5), [0, 0, 0], "unknown is black");
    // Half the largest magnitude: half as saturated.
    let flow = Tensor::new(vec![2, 1, 2], vec![4.0, 2.0, 0.0, 0.0]).unwrap();
    let half = flow_to_rgb(&flow).unwrap().get_pixel(1, 0).0;
    assert!(half[0] == 255 && (120..=135).contains(&half[1]), "{half:?}");
}
