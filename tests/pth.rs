//! PyTorch checkpoints read natively (models::pth, models::pickle): files
//! written by torch.save in both formats (tools/pth_reference.py) read
//! bit-identically to the safetensors file of the same state dict, every
//! command gives the same output from either, and damaged or hostile files
//! are refused by name, in bounded memory, with nothing run.

mod common;

use std::path::{Path, PathBuf};

use common::{dtp_output, missing_fixture, temp_dir};
use dtp::models::pth::PthFormat;
use dtp::models::weights::{Origin, Weights};

const MODELS: [&str; 5] = ["resnet18", "dtp", "flownet2css", "fasterrcnn", "dtypes"];
const FORMATS: [&str; 2] = ["zip", "legacy"];

/// tools/out/pth, or a visible skip (a failure where CI requires it).
fn fixtures() -> Option<PathBuf> {
    let d = Path::new(env!("CARGO_MANIFEST_DIR")).join("tools/out/pth");
    if d.join("refuse_no_tensors_legacy.pth").exists() && d.join("fasterrcnn_legacy.pth").exists() {
        Some(d)
    } else {
        missing_fixture(&format!(
            "no PyTorch checkpoints in {} (make reference-fixtures writes them)",
            d.display()
        ));
        None
    }
}

/// The safetensors file of the same weights as `NAME_{zip,legacy}.pth`:
/// FlowNet2-CSS and Faster R-CNN reuse their own fixtures' files.
fn reference(d: &Path, name: &str) -> PathBuf {
    match name {
        "flownet2css" | "fasterrcnn" => d.join(format!("../{name}/weights.safetensors")),
        _ => d.join(format!("{name}.safetensors")),
    }
}

/// Every tensor of `a` and `b`: same names, dtypes, shapes and bytes.
fn assert_same_tensors(a: &Weights, b: &Weights) {
    let mut ka: Vec<&str> = a.keys().collect();
    let mut kb: Vec<&str> = b.keys().collect();
    ka.sort_unstable();
    kb.sort_unstable();
    assert_eq!(
        ka,
        kb,
        "{} and {}: keys differ",
        a.path().display(),
        b.path().display()
    );
    for k in ka {
        let (da, sa, ra) = a.raw(k).unwrap();
        let (db, sb, rb) = b.raw(k).unwrap();
        assert_eq!((da, &sa), (db, &sb), "{k}: dtype or shape differs");
        assert!(
            ra == rb,
            "{k}: bytes differ between {} and {}",
            a.path().display(),
            b.path().display()
        );
    }
}

#[test]
fn every_checkpoint_reads_as_its_safetensors() {
    let Some(d) = fixtures() else { return };
    for name in MODELS {
        let st = Weights::open(reference(&d, name)).unwrap();
        for fmt in FORMATS {
            let pth = Weights::open(d.join(format!("{name}_{fmt}.pth"))).unwrap();
            assert_same_tensors(&pth, &st);
            let format = if fmt == "zip" {
                PthFormat::Zip
            } else {
                PthFormat::Legacy
            };
            assert!(
                matches!(pth.origin(), Origin::Pth { format: f, .. } if *f == format),
                "{name}_{fmt}.pth: {}",
                pth.origin()
            );
        }
    }
    // The views: a transposed one, and two slices of one storage.
    let w = Weights::open(d.join("dtypes_legacy.pth")).unwrap();
    let t = w.tensor_any("transposed").unwrap();
    let f64s = w.tensor_any("f64").unwrap();
    assert_eq!(t.shape(), [7, 5]);
    assert_eq!(t.data()[5], f64s.data()[1], "transposed[1][0] is f64[0][1]");
    let (a, b) = (
        w.tensor_any("shared_a").unwrap(),
        w.tensor_any("shared_b").unwrap(),
    );
    assert_eq!(a.data()[2], b.data()[0], "base[3] is in both slices");
    assert_eq!(w.tensor_any("empty").unwrap().shape(), [0, 3]);
    assert_eq!(w.tensor_any("scalar").unwrap().data(), [2.5]);
    let e = w.tensor_any("i64").unwrap_err().to_string();
    assert!(e.contains("i64") && e.contains("unsupported dtype"), "{e}");
}

/// `dtp ARGS`, which must succeed.
fn dtp_ok(args: &[&str]) {
    let out = dtp_output(args);
    assert!(
        out.status.success(),
        "dtp {args:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
}

/// `dtp infer MODEL` on the .safetensors and both .pth files of `name`:
/// the outputs must be the same bits.
fn infer_three(name: &str, model: &str, extra: &[&str]) {
    let Some(d) = fixtures() else { return };
    let dir = temp_dir("pth", &format!("infer-{name}"));
    let input = d.join(format!("{name}_input.safetensors"));
    let mut outputs = Vec::new();
    for (i, w) in [
        reference(&d, name),
        d.join(format!("{name}_zip.pth")),
        d.join(format!("{name}_legacy.pth")),
    ]
    .iter()
    .enumerate()
    {
        let out = dir.join(format!("{i}.out.safetensors"));
        let mut args = vec![
            "infer",
            model,
            "--weights",
            w.to_str().unwrap(),
            "--input",
            input.to_str().unwrap(),
            "--output",
            out.to_str().unwrap(),
        ];
        args.extend_from_slice(extra);
        dtp_ok(&args);
        outputs.push(Weights::open(&out).unwrap());
    }
    assert_same_tensors(&outputs[1], &outputs[0]);
    assert_same_tensors(&outputs[2], &outputs[0]);
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn infer_dtp_from_pth_is_bit_identical() {
    infer_three("dtp", "resnet18", &[]);
}

#[test]
fn infer_flownet2css_from_pth_is_bit_identical() {
    infer_three("flownet2css", "flownet2css", &[]);
}

#[test]
fn infer_fasterrcnn_from_pth_is_bit_identical() {
    infer_three(
        "fasterrcnn",
        "fasterrcnn",
        &["--min-size", "64", "--max-size", "96"],
    );
}

#[test]
fn imagenet_init_from_pth_is_bit_identical() {
    let Some(d) = fixtures() else { return };
    let input = dtp::models::DtpInput::from_channels(18).unwrap();
    let init = |file: &str| {
        let spec = dtp::train::init::InitSpec::ImageNet(d.join(file));
        dtp::train::init::init_model(&spec, input, 7).unwrap()
    };
    let st = init("resnet18.safetensors");
    for fmt in FORMATS {
        let pth = init(&format!("resnet18_{fmt}.pth"));
        for ((na, a), (nb, b)) in pth.named_tensors().iter().zip(st.named_tensors()) {
            assert_eq!(na, &nb);
            let bits = |t: &dtp::Tensor| t.data().iter().map(|v| v.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(a), bits(b), "{fmt}: {na} differs");
        }
    }
}

#[test]
fn convert_pth_writes_the_same_tensors_with_their_origin() {
    let Some(d) = fixtures() else { return };
    let dir = temp_dir("pth", "convert");
    for (file, reference) in [
        ("dtp_zip.pth", "dtp.safetensors"),
        ("dtypes_legacy.pth", "dtypes.safetensors"),
    ] {
        let out = dir.join(format!("{file}.safetensors"));
        dtp_ok(&[
            "convert",
            "pth",
            d.join(file).to_str().unwrap(),
            "-o",
            out.to_str().unwrap(),
        ]);
        let w = Weights::open(&out).unwrap();
        assert_same_tensors(&w, &Weights::open(d.join(reference)).unwrap());
        assert_eq!(w.metadata()["source"], file);
        assert!(w.metadata()["source_format"].starts_with("PyTorch"));
    }
    // --key chooses the state dict; a key that is not there lists the keys.
    let out = dir.join("keyed.safetensors");
    let src = d.join("dtp_legacy.pth");
    dtp_ok(&[
        "convert",
        "pth",
        src.to_str().unwrap(),
        "-o",
        out.to_str().unwrap(),
        "--key",
        "state_dict",
    ]);
    let o = dtp_output(&[
        "convert",
        "pth",
        src.to_str().unwrap(),
        "-o",
        out.to_str().unwrap(),
        "--key",
        "model",
    ]);
    let e = common::stderr_failed(&o);
    assert!(
        e.contains("no key `model`") && e.contains("`state_dict`"),
        "{e}"
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn hostile_and_damaged_checkpoints_are_refused_by_name_in_bounded_memory() {
    let Some(d) = fixtures() else { return };
    let dir = temp_dir("pth", "refuse");
    let marker = d.join("pwned");
    let _ = std::fs::remove_file(&marker);
    let cases = [
        ("refuse_os_system_zip.pth", "refused global `posix.system`"),
        (
            "refuse_os_system_legacy.pth",
            "refused global `posix.system`",
        ),
        ("refuse_eval.pth", "refused global `__builtin__.eval`"),
        (
            "refuse_short_storage.pth",
            "claims 64 float32 elements (256 bytes) and holds 100 bytes",
        ),
        (
            "refuse_huge_size.pth",
            "claims 4611686018427387904 float32 elements",
        ),
        (
            "refuse_huge_view.pth",
            "reads element 4611686018427387903 of a storage of 4",
        ),
        ("refuse_zip_bomb.pth", "is compressed (deflate)"),
        ("refuse_no_tensors_zip.pth", "no tensors"),
        ("refuse_no_tensors_legacy.pth", "no tensors"),
    ];
    let mut peak_kb = 0;
    for (file, expected) in cases {
        let path = d.join(file);
        let out = dir.join("out.safetensors");
        // Through a model's loader and through the converter.
        for args in [
            vec![
                "infer",
                "resnet18",
                "--weights",
                path.to_str().unwrap(),
                "--input",
                path.to_str().unwrap(),
                "--output",
                out.to_str().unwrap(),
            ],
            vec![
                "convert",
                "pth",
                path.to_str().unwrap(),
                "-o",
                out.to_str().unwrap(),
            ],
        ] {
            let (ok, e, kb) = run_measured(&args);
            assert!(!ok, "{file}: dtp {} accepted it", args[0]);
            assert!(e.contains(file) && e.contains(expected), "{file}: {e}");
            assert!(!e.contains("panicked"), "{file}: {e}");
            assert!(!out.exists(), "{file}: an output was written");
            peak_kb = peak_kb.max(kb);
        }
    }
    assert!(!marker.exists(), "a refused pickle ran its command");
    // The binary's own footprint and the file, never what a file claims
    // (2^62 elements, a 256 MB storage deflated to 256 kB).
    eprintln!("largest resident set of a refusal: {} MB", peak_kb / 1024);
    assert!(peak_kb < 200 * 1024, "{peak_kb} kB resident");
    std::fs::remove_dir_all(&dir).unwrap();
}

/// `dtp ARGS`: whether it succeeded, its stderr, and its peak resident set
/// in kB, by GNU time (a child's own rusage would count this test process's
/// memory too: Linux keeps the parent's high-water mark across fork and exec).
fn run_measured(args: &[&str]) -> (bool, String, i64) {
    let out = std::process::Command::new("/usr/bin/time")
        .args(["-f", "peak-kb %M"])
        .arg(common::dtp_bin())
        .args(args)
        .output()
        .expect("GNU time (Debian's `time`, which scripts/setup-system.sh installs)");
    let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
    let kb = stderr
        .lines()
        .filter_map(|l| l.strip_prefix("peak-kb "))
        .next_back()
        .and_then(|v| v.trim().parse().ok())
        .unwrap_or_else(|| panic!("no peak from /usr/bin/time: {stderr}"));
    (out.status.success(), stderr, kb)
}

#[test]
fn truncated_checkpoints_are_refused() {
    let Some(d) = fixtures() else { return };
    for file in [
        "dtypes_zip.pth",
        "dtypes_legacy.pth",
        "dtp_zip.pth",
        "dtp_legacy.pth",
    ] {
        let bytes = std::fs::read(d.join(file)).unwrap();
        let cuts: Vec<usize> = if bytes.len() < 5000 {
            (0..bytes.len()).collect()
        } else {
            (0..64)
                .map(|i| i * bytes.len() / 64)
                .chain([bytes.len() - 1])
                .collect()
        };
        for n in cuts {
            match Weights::from_bytes(file, bytes[..n].to_vec()) {
                Ok(_) => panic!("{file} cut to {n} of {} bytes was read", bytes.len()),
                Err(e) => assert!(e.to_string().contains(file), "{e}"),
            }
        }
    }
}

/// A torch.save-style zip of `pickle` and storages `0`..: a pickle can be
/// mutated and stay inside a well-formed archive (its CRC recomputed).
fn zip_of(pickle: &[u8], storages: &[Vec<u8>]) -> Vec<u8> {
    use std::io::Write;
    let mut z = zip::ZipWriter::new(std::io::Cursor::new(Vec::new()));
    let opt =
        zip::write::SimpleFileOptions::default().compression_method(zip::CompressionMethod::Stored);
    z.start_file("archive/data.pkl", opt).unwrap();
    z.write_all(pickle).unwrap();
    for (i, s) in storages.iter().enumerate() {
        z.start_file(format!("archive/data/{i}"), opt).unwrap();
        z.write_all(s).unwrap();
    }
    z.finish().unwrap().into_inner()
}

/// The entries of a stored zip, in order.
fn unzip(bytes: &[u8]) -> Vec<(String, Vec<u8>)> {
    use std::io::Read;
    let mut a = zip::ZipArchive::new(std::io::Cursor::new(bytes)).unwrap();
    (0..a.len())
        .map(|i| {
            let mut f = a.by_index(i).unwrap();
            let mut v = Vec::new();
            f.read_to_end(&mut v).unwrap();
            (f.name().unwrap().to_string(), v)
        })
        .collect()
}

fn mutate(good: &[u8], rng: &mut impl rand::Rng) -> Vec<u8> {
    let mut b = good.to_vec();
    for _ in 0..rng.gen_range(1..4) {
        if b.is_empty() {
            break;
        }
        let at = rng.gen_range(0..b.len());
        match rng.gen_range(0..6) {
            0 => b[at] ^= 1 << rng.gen_range(0..8),
            1 => b[at] = rng.gen(),
            2 => {
                // A length or count field: small, huge or negative.
                let v: u32 =
                    [0, 1, 0xff, 0xffff, 0x7fff_ffff, 0xffff_ffff, rng.gen()][rng.gen_range(0..7)];
                let n = 4.min(b.len() - at);
                b[at..at + n].copy_from_slice(&v.to_le_bytes()[..n]);
            }
            3 => {
                let junk: Vec<u8> = (0..rng.gen_range(1..16)).map(|_| rng.gen()).collect();
                b.splice(at..at, junk);
            }
            4 => {
                let n = rng.gen_range(1..16).min(b.len() - at);
                b.drain(at..at + n);
            }
            _ => b.truncate(at),
        }
    }
    b
}

/// Reads what a model would: every tensor, as f32 where it converts.
fn read_all(bytes: Vec<u8>) -> dtp::Result<()> {
    let w = Weights::from_bytes("fuzz.pth", bytes)?;
    let names: Vec<String> = w.keys().map(String::from).collect();
    for n in names {
        w.raw(&n)?;
        let _ = w.tensor_any(&n);
    }
    Ok(())
}

/// CI's bounded mutation loop for both formats (`DTP_FUZZ_SECONDS` each,
/// 10 by default); fuzz/ holds the coverage-guided targets.
#[test]
fn mutated_checkpoints_never_panic() {
    use rand::SeedableRng;
    let Some(d) = fixtures() else { return };
    let seconds: f64 = std::env::var("DTP_FUZZ_SECONDS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(10.0);
    let seed = common::seed(0x9771);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let zip_file = std::fs::read(d.join("dtypes_zip.pth")).unwrap();
    let entries = unzip(&zip_file);
    let pickle = entries
        .iter()
        .find(|(n, _)| n.ends_with("data.pkl"))
        .unwrap()
        .1
        .clone();
    let storages: Vec<Vec<u8>> = (0..)
        .map_while(|i| {
            let name = format!("/data/{i}");
            entries
                .iter()
                .find(|(n, _)| n.ends_with(&name))
                .map(|(_, v)| v.clone())
        })
        .collect();
    let legacy = std::fs::read(d.join("dtypes_legacy.pth")).unwrap();
    type Make<'a> = Box<dyn Fn(&mut rand_chacha::ChaCha8Rng) -> Vec<u8> + 'a>;
    let kinds: [(&str, Make); 3] = [
        ("legacy file", Box::new(|r| mutate(&legacy, r))),
        ("zip file", Box::new(|r| mutate(&zip_file, r))),
        (
            "pickle in a zip",
            Box::new(|r| zip_of(&mutate(&pickle, r), &storages)),
        ),
    ];
    for (what, make) in kinds {
        let start = std::time::Instant::now();
        let (mut runs, mut read) = (0usize, 0usize);
        while start.elapsed().as_secs_f64() < seconds {
            let bytes = make(&mut rng);
            let got = std::panic::catch_unwind(|| read_all(bytes.clone()));
            match got {
                Err(_) => {
                    let keep = Path::new(env!("CARGO_MANIFEST_DIR"))
                        .join("target")
                        .join(format!("fuzz-pth-{seed}-{runs}"));
                    std::fs::write(&keep, &bytes).unwrap();
                    panic!(
                        "{what}, mutation {runs} (seed {seed}) panicked; kept in {}",
                        keep.display()
                    );
                }
                Ok(Err(e)) => assert!(e.to_string().contains("fuzz.pth"), "{e}"),
                Ok(Ok(())) => read += 1,
            }
            runs += 1;
        }
        eprintln!("{what}: {runs} mutations in {seconds} s, {read} still read, none panicked");
    }
}

#[test]
fn a_dtp_model_loads_from_the_authors_wrapping() {
    let Some(d) = fixtures() else { return };
    let st = dtp::models::DtpModel::load(&d.join("dtp.safetensors")).unwrap();
    for fmt in FORMATS {
        // {'state_dict': {'module.' + key: ...}, 'epoch': ...}: no metadata,
        // so the paper's model (flows from conv1, correction, 224).
        let m = dtp::models::DtpModel::load(&d.join(format!("dtp_{fmt}.pth"))).unwrap();
        assert_eq!(m.metadata(), st.metadata());
        assert_eq!(m.metadata()["input"], "flow9");
        for ((na, a), (nb, b)) in m.net.named_tensors().iter().zip(st.net.named_tensors()) {
            assert_eq!(na, &nb);
            assert!(
                a.data()
                    .iter()
                    .zip(b.data())
                    .all(|(x, y)| x.to_bits() == y.to_bits()),
                "{na}"
            );
        }
    }
}

/// A protocol-2 pickle of `{name: _rebuild_tensor_v2(storage "0" of
/// `numel` floats, offset, (size,), (1,), False, OrderedDict())}` for each
/// `(name, offset, size)`, the storage memoised and shared.
fn views_pickle(numel: u32, views: &[(&str, u64, u32)]) -> Vec<u8> {
    let mut p = b"\x80\x02}(".to_vec();
    for (i, (name, offset, size)) in views.iter().enumerate() {
        p.push(b'X');
        p.extend((name.len() as u32).to_le_bytes());
        p.extend(name.as_bytes());
        p.extend(b"ctorch._utils\n_rebuild_tensor_v2\n(");
        if i == 0 {
            p.extend(b"(X\x07\x00\x00\x00storagectorch\nFloatStorage\nX\x01\x00\x00\x000");
            p.extend(b"X\x03\x00\x00\x00cpuJ");
            p.extend(numel.to_le_bytes());
            p.extend(b"tQq\x01");
        } else {
            p.extend(b"h\x01");
        }
        p.extend(b"\x8a\x08");
        p.extend(offset.to_le_bytes());
        p.push(b'J');
        p.extend(size.to_le_bytes());
        p.extend(b"\x85K\x01\x85\x89ccollections\nOrderedDict\n)RtR");
    }
    p.extend(b"u.");
    p
}

#[test]
fn an_empty_tensor_s_offset_is_never_read() {
    // Found by the mutation loop: an empty view whose offset points past
    // the file (here 2^63 - 1 elements in) panicked on a slice.
    let pickle = views_pickle(4, &[("empty", (1 << 63) - 1, 0), ("full", 0, 4)]);
    let w = Weights::from_bytes("empty.pth", zip_of(&pickle, &[vec![0u8; 16]])).unwrap();
    assert_eq!(w.tensor_any("empty").unwrap().shape(), [0]);
    assert_eq!(w.tensor_any("full").unwrap().data(), [0.0; 4]);
}

#[test]
fn views_sharing_a_storage_may_not_claim_many_times_the_file() {
    let numel = 1 << 18; // 1 MiB of f32
    let storage = vec![0u8; 4 << 18];
    let names: Vec<String> = (0..8).map(|i| format!("view{i}")).collect();
    // Two views of the whole storage: shared storages are fine.
    let two: Vec<(&str, u64, u32)> = names[..2].iter().map(|n| (n.as_str(), 0, numel)).collect();
    let w = Weights::from_bytes(
        "two.pth",
        zip_of(&views_pickle(numel, &two), std::slice::from_ref(&storage)),
    );
    assert_eq!(w.unwrap().keys().count(), 2);
    // Eight: 8 MiB claimed from a file of 1 MiB, past 4x the file (+1 MiB).
    let eight: Vec<(&str, u64, u32)> = names.iter().map(|n| (n.as_str(), 0, numel)).collect();
    let e = Weights::from_bytes(
        "eight.pth",
        zip_of(&views_pickle(numel, &eight), &[storage]),
    )
    .err()
    .expect("refused")
    .to_string();
    assert!(
        e.contains("eight.pth") && e.contains("more than 4 times the file"),
        "{e}"
    );
}
