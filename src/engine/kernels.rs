//! What a pipeline is made from: a WGSL source and an entry point in it. The
//! engine knows no op; each op family declares its `Shader` and `Kernel`s
//! beside its launchers. A pipeline is keyed by `Kernel`, so each compiles
//! once per device, whatever the input sizes.

use std::hash::{Hash, Hasher};

/// One WGSL file: its name under shaders/ and its text.
pub struct Shader {
    pub file: &'static str,
    pub source: &'static str,
}

impl Shader {
    pub const fn new(file: &'static str, source: &'static str) -> Shader {
        Shader { file, source }
    }
}

impl std::fmt::Debug for Shader {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.file)
    }
}

/// Shaders are told apart by file name: two files cannot share one.
impl PartialEq for Shader {
    fn eq(&self, other: &Shader) -> bool {
        self.file == other.file
    }
}

impl Eq for Shader {}

impl Hash for Shader {
    fn hash<H: Hasher>(&self, state: &mut H) {
        self.file.hash(state);
    }
}

/// One compute entry point of a shader.
#[derive(Clone, Copy)]
pub struct Kernel {
    pub shader: &'static Shader,
    pub entry: &'static str,
}

impl Kernel {
    pub const fn new(shader: &'static Shader, entry: &'static str) -> Kernel {
        Kernel { shader, entry }
    }
}

impl std::fmt::Debug for Kernel {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}:{}", self.shader.file, self.entry)
    }
}

impl PartialEq for Kernel {
    fn eq(&self, other: &Kernel) -> bool {
        self.entry == other.entry && self.shader == other.shader
    }
}

impl Eq for Kernel {}

impl Hash for Kernel {
    fn hash<H: Hasher>(&self, state: &mut H) {
        self.shader.hash(state);
        self.entry.hash(state);
    }
}
