//! `cargo fuzz run pth_legacy`: PyTorch's legacy checkpoint format (five
//! pickles, then the raw storages), as whole files. Nothing may panic; what
//! loads must read back, tensor by tensor.
#![no_main]

use libfuzzer_sys::fuzz_target;

use dtp::models::weights::Weights;

fuzz_target!(|data: &[u8]| {
    if let Ok(w) = Weights::from_bytes("fuzz.pth", data.to_vec()) {
        let names: Vec<String> = w.keys().map(String::from).collect();
        for n in names {
            let (dtype, shape, raw) = w.raw(&n).unwrap();
            assert_eq!(raw.len(), shape.iter().product::<usize>() * dtype.size());
            let _ = w.tensor_any(&n);
        }
    }
});
