//! The WGSL sources, embedded at compile time, and a tiny preprocessor:
//! - `//!include name.wgsl` on its own line inserts another shader file (once per file);
//! - a file whose first line is `//!snippet` is include-only: it uses names its includers
//!   declare, so it is never compiled alone; it is validated as part of every includer (a test
//!   checks that each snippet has one);
//! - constants shared with Rust are injected: the `const ACT_*` and `const BIN_*` lines take
//!   the values of `ops::Act::code` and `ops::BinOp::code` ([`crate::ops::Act::WGSL_CONSTS`],
//!   [`crate::ops::BinOp::WGSL_CONSTS`]), whatever the file says;
//! - a *define* `(NAME, value)` replaces the line `const NAME: T = ...;` with the given value,
//!   so one source gives several tile configurations (workgroup arrays need `const` sizes);
//! - a *type define* `(NAME, 16 | 32)` replaces the line `alias NAME = f32;` (or `f16`) with
//!   `alias NAME = f16;` / `f32`: the storage type of a binding (`var<storage> X:
//!   array<XT>`, loads written `f32(X[i])`, stores `XT(v)`), so one source serves both
//!   precisions; `enable f16;` is prepended when any alias resolves to f16;
//! - `//!for i in 0..N` ... `//!end` repeats its lines with `{i}` replaced by 0..N-1 (N a
//!   literal or an integer const): register-blocked inner loops become straight-line code
//!   with scalar accumulators, which lavapipe (and every driver) keeps in registers.
//! Errors (naga parse/validation) are mapped back to `shaders/<file>:<line>:<col>`.

use crate::bail;
use crate::error::Result;

macro_rules! shader_table {
    ($($name:literal),* $(,)?) => {
        /// Every shader file in `shaders/` (a test checks that the directory and this table agree).
        pub const SHADERS: &[(&str, &str)] = &[
            $(($name, include_str!(concat!("../../shaders/", $name)))),*
        ];
    };
}

shader_table!(
    "attention3d.wgsl",
    "common.wgsl",
    "concat.wgsl",
    "conv.wgsl",
    "conv_io.wgsl",
    "conv_sg.wgsl",
    "elementwise.wgsl",
    "ev_rectify.wgsl",
    "ev_sort.wgsl",
    "ev_stack.wgsl",
    "ev_stats.wgsl",
    "ev_voxel.wgsl",
    "norm.wgsl",
    "permute.wgsl",
    "region.wgsl",
    "resize.wgsl",
    "scan.wgsl",
    "softfloat.wgsl",
    "softfloat_test.wgsl",
    "softmax.wgsl",
    "gwc.wgsl",
    "lookup.wgsl",
    "convex_up.wgsl",
    "gru.wgsl",
    "warp.wgsl",
);

/// The source of a shader: embedded, or read from `<shader_dir>/<name>` when the device
/// options name a folder (`BICMP_SHADER_DIR` at the CLI: kernel development without
/// rebuilding).
pub fn source(name: &str) -> Option<&'static str> {
    let embedded = SHADERS.iter().find(|(n, _)| *n == name).map(|(_, s)| *s)?;
    if let Some(dir) = &super::options().shader_dir {
        if let Ok(text) = std::fs::read_to_string(std::path::Path::new(&dir).join(name)) {
            return Some(Box::leak(text.into_boxed_str()));
        }
    }
    Some(embedded)
}

/// A preprocessed shader and a map from its lines back to (file, line).
pub struct Preprocessed {
    pub text: String,
    lines: Vec<(&'static str, usize)>,
}

impl Preprocessed {
    /// `file:line` of a 1-based line of the preprocessed text.
    pub fn origin(&self, line: usize) -> (&'static str, usize) {
        self.lines
            .get(line.saturating_sub(1))
            .copied()
            .unwrap_or(("?", line))
    }
}

/// Whether a shader file is an include-only snippet (first line `//!snippet`).
pub fn is_snippet(name: &str) -> bool {
    source(name).is_some_and(|s| s.lines().next().is_some_and(|l| l.trim() == "//!snippet"))
}

/// The constants injected into every shader: `(name, value)`. Every `const` whose name has
/// one of [`INJECTED_PREFIXES`] must be one of them.
fn injected() -> Vec<(&'static str, i64)> {
    let act = crate::ops::Act::WGSL_CONSTS
        .iter()
        .map(|&(n, a)| (n, a.code() as i64));
    let bin = crate::ops::BinOp::WGSL_CONSTS
        .iter()
        .map(|&(n, b)| (n, b.code() as i64));
    act.chain(bin).collect()
}

const INJECTED_PREFIXES: [&str; 2] = ["ACT_", "BIN_"];

pub fn preprocess(name: &str, defines: &[(&str, i64)]) -> Result<Preprocessed> {
    if is_snippet(name) {
        bail!("shaders/{name} is an include-only snippet: compile a shader that includes it");
    }
    let mut lines: Vec<(String, (&'static str, usize))> = Vec::new();
    let mut included: Vec<&'static str> = Vec::new();
    let mut used = vec![false; defines.len()];
    expand(name, defines, &mut used, &mut included, &mut lines, 0)?;
    for (i, u) in used.iter().enumerate() {
        if !u {
            bail!(
                "shader {name}: define {} matches no `const {}` or `alias {}` line",
                defines[i].0,
                defines[i].0,
                defines[i].0
            );
        }
    }
    let consts = integer_consts(&lines);
    let mut out = Preprocessed {
        text: String::new(),
        lines: Vec::new(),
    };
    if lines.iter().any(|(l, _)| is_f16_alias(l)) {
        out.text.push_str("enable f16;\n");
        let fname = SHADERS
            .iter()
            .find(|(n, _)| *n == name)
            .map_or("?", |(n, _)| *n);
        out.lines.push((fname, 0));
    }
    unroll(&lines, &consts, &[], &mut out)?;
    Ok(out)
}

/// Whether a (preprocessed) line declares a type alias to f16.
fn is_f16_alias(l: &str) -> bool {
    let t = l.trim_start();
    t.starts_with("alias ") && t.trim_end().ends_with("= f16;")
}

/// Integer `const NAME: u32|i32 = <expr>;` values, where expr is a sum of products of
/// literals and earlier constants (enough for tile sizes).
fn integer_consts(lines: &[(String, (&'static str, usize))]) -> Vec<(String, i64)> {
    let mut known: Vec<(String, i64)> = Vec::new();
    for (l, _) in lines {
        let Some(rest) = l.trim_start().strip_prefix("const ") else {
            continue;
        };
        let Some((lhs, rhs)) = rest.split_once('=') else {
            continue;
        };
        let Some((cname, ty)) = lhs.split_once(':') else {
            continue;
        };
        if !matches!(ty.trim(), "u32" | "i32") {
            continue;
        }
        let expr = rhs.trim().trim_end_matches(';');
        let eval = |e: &str| -> Option<i64> {
            let mut sum = 0i64;
            for term in e.split('+') {
                let mut prod = 1i64;
                for f in term.split('*') {
                    let f = f.trim().trim_end_matches('u').trim_end_matches('i');
                    let v = f
                        .parse::<i64>()
                        .ok()
                        .or_else(|| known.iter().find(|(n, _)| n == f.trim()).map(|(_, v)| *v))?;
                    prod *= v;
                }
                sum += prod;
            }
            Some(sum)
        };
        if let Some(v) = eval(expr) {
            known.push((cname.trim().to_string(), v));
        }
    }
    known
}

/// Expand `//!for VAR in A..B` ... `//!end` blocks, substituting `{VAR}` (A, B: literals or
/// integer consts). Nested blocks are allowed.
fn unroll(
    lines: &[(String, (&'static str, usize))],
    consts: &[(String, i64)],
    vars: &[(String, i64)],
    out: &mut Preprocessed,
) -> Result<()> {
    let mut k = 0;
    while k < lines.len() {
        let (line, origin) = &lines[k];
        let t = line.trim_start();
        if let Some(spec) = t.strip_prefix("//!for ") {
            let bad = || {
                crate::err!(
                    "shaders/{}:{}: expected `//!for VAR in A..B`",
                    origin.0,
                    origin.1
                )
            };
            let (var, range) = spec.split_once(" in ").ok_or_else(bad)?;
            let (a, b) = range.trim().split_once("..").ok_or_else(bad)?;
            let val = |x: &str| -> Result<i64> {
                let x = x.trim();
                x.parse::<i64>()
                    .ok()
                    .or_else(|| consts.iter().find(|(n, _)| n == x).map(|(_, v)| *v))
                    .ok_or_else(|| {
                        crate::err!(
                            "shaders/{}:{}: unknown loop bound '{x}'",
                            origin.0,
                            origin.1
                        )
                    })
            };
            let (a, b) = (val(a)?, val(b)?);
            // Find the matching //!end.
            let mut depth = 1;
            let mut e = k + 1;
            while e < lines.len() {
                let te = lines[e].0.trim_start();
                if te.starts_with("//!for ") {
                    depth += 1;
                } else if te.starts_with("//!end") {
                    depth -= 1;
                    if depth == 0 {
                        break;
                    }
                }
                e += 1;
            }
            if e >= lines.len() {
                bail!(
                    "shaders/{}:{}: `//!for` without `//!end`",
                    origin.0,
                    origin.1
                );
            }
            for v in a..b {
                let mut vs = vars.to_vec();
                vs.push((var.trim().to_string(), v));
                unroll(&lines[k + 1..e], consts, &vs, out)?;
            }
            k = e + 1;
            continue;
        }
        let mut text = line.clone();
        for (n, v) in vars {
            text = text.replace(&format!("{{{n}}}"), &v.to_string());
        }
        out.text.push_str(&text);
        out.text.push('\n');
        out.lines.push(*origin);
        k += 1;
    }
    Ok(())
}

fn expand(
    name: &str,
    defines: &[(&str, i64)],
    used: &mut [bool],
    included: &mut Vec<&'static str>,
    out: &mut Vec<(String, (&'static str, usize))>,
    depth: usize,
) -> Result<()> {
    if depth > 8 {
        bail!("shader {name}: include nesting too deep");
    }
    let Some(&(fname, _)) = SHADERS.iter().find(|(n, _)| *n == name) else {
        bail!("unknown shader '{name}' (not in src/gpu/shaders.rs)");
    };
    let src = source(fname).unwrap_or("");
    if included.contains(&fname) {
        return Ok(());
    }
    included.push(fname);
    for (i, line) in src.lines().enumerate() {
        let t = line.trim_start();
        if let Some(inc) = t.strip_prefix("//!include ") {
            expand(inc.trim(), defines, used, included, out, depth + 1)?;
            continue;
        }
        let mut text = line.to_string();
        if let Some(rest) = t.strip_prefix("alias ") {
            if let Some((aname, _)) = rest.split_once('=') {
                let aname = aname.trim();
                if let Some(k) = defines.iter().position(|(d, _)| *d == aname) {
                    used[k] = true;
                    let ty = match defines[k].1 {
                        16 => "f16",
                        32 => "f32",
                        v => bail!(
                            "shaders/{fname}:{}: type define {aname} = {v} (expected 16 or 32)",
                            i + 1
                        ),
                    };
                    text = format!("alias {aname} = {ty};");
                }
            }
        }
        if let Some(rest) = t.strip_prefix("const ") {
            if let Some((lhs, _)) = rest.split_once('=') {
                if let Some((cname, ty)) = lhs.split_once(':') {
                    let (cname, ty) = (cname.trim(), ty.trim());
                    let value = if let Some(k) = defines.iter().position(|(d, _)| *d == cname) {
                        used[k] = true;
                        Some(defines[k].1)
                    } else if let Some(&(_, v)) = injected().iter().find(|(n, _)| *n == cname) {
                        Some(v)
                    } else if INJECTED_PREFIXES.iter().any(|p| cname.starts_with(p)) {
                        bail!(
                            "shaders/{fname}:{}: {cname} is not a code Rust injects (ops::Act, ops::BinOp)",
                            i + 1
                        );
                    } else {
                        None
                    };
                    if let Some(v) = value {
                        let lit = match ty {
                            "u32" => format!("{v}u"),
                            "i32" => format!("{v}i"),
                            "f32" => format!("{v}.0"),
                            "bool" => (if v != 0 { "true" } else { "false" }).to_string(),
                            _ => bail!(
                                "shaders/{fname}:{}: define {cname} has unsupported type {ty}",
                                i + 1
                            ),
                        };
                        text = format!("const {cname}: {ty} = {lit};");
                    }
                }
            }
        }
        out.push((text, (fname, i + 1)));
    }
    Ok(())
}

/// Parse and validate with naga; returns the module and its validation info.
/// Errors read `shaders/<file>:<line>:<col>: <message>`.
pub fn validate(
    name: &str,
    defines: &[(&str, i64)],
) -> Result<(naga::Module, naga::valid::ModuleInfo, Preprocessed)> {
    let pp = preprocess(name, defines)?;
    // `shaders/<file>:<line>:<col>` of a naga source location in the preprocessed text.
    let at = |loc: Option<naga::SourceLocation>| match loc {
        Some(l) => {
            let (f, line) = pp.origin(l.line_number as usize);
            format!("shaders/{f}:{line}:{}", l.line_position)
        }
        None => format!("shaders/{name}:0:0"),
    };
    let module = naga::front::wgsl::parse_str(&pp.text)
        .map_err(|e| crate::err!("{}: {}", at(e.location(&pp.text)), e.message()))?;
    let mut v = naga::valid::Validator::new(
        naga::valid::ValidationFlags::all(),
        naga::valid::Capabilities::all(),
    );
    let info = v
        .validate(&module)
        .map_err(|e| crate::err!("{}: {}", at(e.location(&pp.text)), e.as_inner()))?;
    Ok((module, info, pp))
}

/// Portable limits we hold every kernel to (wgpu does not check workgroup memory itself).
pub const MAX_INVOCATIONS: u32 = 256;
pub const MAX_WORKGROUP_BYTES: u32 = 16 * 1024;

/// Workgroup size and workgroup-memory bytes of an entry point.
pub fn entry_resources(
    module: &naga::Module,
    info: &naga::valid::ModuleInfo,
    entry: &str,
) -> Result<(u32, u32)> {
    let Some(idx) = module.entry_points.iter().position(|e| e.name == entry) else {
        bail!("shader has no entry point '{entry}'");
    };
    let ep = &module.entry_points[idx];
    let fi = info.get_entry_point(idx);
    let inv = ep.workgroup_size.iter().product::<u32>();
    let mut bytes = 0u32;
    for (h, g) in module.global_variables.iter() {
        if g.space == naga::AddressSpace::WorkGroup && !fi[h].is_empty() {
            bytes += module.types[g.ty].inner.size(module.to_ctx());
        }
    }
    Ok((inv, bytes))
}

/// The storage buffers of bind group 0 that an entry point uses, as `(binding, read_only)`,
/// sorted by binding: the access mode its automatic bind group layout declares for each.
pub fn entry_storage_access(
    module: &naga::Module,
    info: &naga::valid::ModuleInfo,
    entry: &str,
) -> Result<Vec<(u32, bool)>> {
    let Some(idx) = module.entry_points.iter().position(|e| e.name == entry) else {
        bail!("shader has no entry point '{entry}'");
    };
    let fi = info.get_entry_point(idx);
    let mut out = Vec::new();
    for (h, g) in module.global_variables.iter() {
        if let (naga::AddressSpace::Storage { access }, Some(b)) = (g.space, &g.binding) {
            if b.group == 0 && !fi[h].is_empty() {
                out.push((b.binding, !access.contains(naga::StorageAccess::STORE)));
            }
        }
    }
    out.sort_unstable();
    Ok(out)
}

/// What an entry point binds in group 0, from naga's reflection: the launch contract that
/// [`crate::gpu::Gpu::launch`] checks every dispatch against.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct EntryLayout {
    /// Words of the uniform struct at binding 0 (the `Params` of the file), `None` when the
    /// entry point uses no uniform.
    pub params_words: Option<usize>,
    /// The storage buffers it uses as `(binding, read_only)`, sorted by binding.
    pub storage: Vec<(u32, bool)>,
}

/// The [`EntryLayout`] of `entry`. A uniform elsewhere than binding 0, or a binding kind the
/// launch path does not bind (textures, samplers), is an error.
pub fn entry_layout(
    module: &naga::Module,
    info: &naga::valid::ModuleInfo,
    entry: &str,
) -> Result<EntryLayout> {
    let Some(idx) = module.entry_points.iter().position(|e| e.name == entry) else {
        bail!("shader has no entry point '{entry}'");
    };
    let fi = info.get_entry_point(idx);
    let mut params_words = None;
    for (h, g) in module.global_variables.iter() {
        let Some(b) = &g.binding else { continue };
        if fi[h].is_empty() {
            continue;
        }
        if b.group != 0 {
            bail!(
                "entry {entry}: binding group {} (only group 0 is bound)",
                b.group
            );
        }
        match g.space {
            naga::AddressSpace::Uniform if b.binding == 0 => {
                params_words = Some(module.types[g.ty].inner.size(module.to_ctx()) as usize / 4);
            }
            naga::AddressSpace::Storage { .. } => {}
            other => bail!(
                "entry {entry}: binding {} in {other:?} (the launch path binds the uniform Params at 0 and storage buffers)",
                b.binding
            ),
        }
    }
    Ok(EntryLayout {
        params_words,
        storage: entry_storage_access(module, info, entry)?,
    })
}

/// Check an entry point against the portable limits.
pub fn check_portable(
    name: &str,
    entry: &str,
    module: &naga::Module,
    info: &naga::valid::ModuleInfo,
) -> Result<()> {
    let (inv, bytes) = entry_resources(module, info, entry)?;
    if inv > MAX_INVOCATIONS {
        bail!("shaders/{name} entry {entry}: {inv} invocations per workgroup, over the portable {MAX_INVOCATIONS}");
    }
    if bytes > MAX_WORKGROUP_BYTES {
        bail!("shaders/{name} entry {entry}: {bytes} bytes of workgroup memory, over the portable {MAX_WORKGROUP_BYTES}");
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_shader_file_is_registered() {
        let dir = concat!(env!("CARGO_MANIFEST_DIR"), "/shaders");
        let mut on_disk: Vec<String> = std::fs::read_dir(dir)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .filter(|n| n.ends_with(".wgsl"))
            .collect();
        on_disk.sort();
        let mut table: Vec<String> = SHADERS.iter().map(|(n, _)| n.to_string()).collect();
        table.sort();
        assert_eq!(
            on_disk, table,
            "shaders/ and the table in src/gpu/shaders.rs disagree"
        );
    }

    /// Every shader parses and validates with naga, and every entry point stays within the
    /// portable limits (<= 256 invocations, <= 16 KiB workgroup memory) with its default
    /// defines. Ops that pick other tile defines are checked again when their pipeline is built.
    /// Snippets are validated through their includers, and every snippet has one.
    #[test]
    fn every_shader_validates_within_portable_limits() {
        for (name, _) in SHADERS {
            if is_snippet(name) {
                assert!(validate(name, &[]).is_err(), "{name} compiled alone");
                let includer = SHADERS.iter().find(|(n, src)| {
                    !is_snippet(n)
                        && src
                            .lines()
                            .any(|l| l.trim() == format!("//!include {name}"))
                });
                assert!(
                    includer.is_some(),
                    "snippet {name} is included by no shader"
                );
                continue;
            }
            let (module, info, _) = validate(name, &[]).unwrap_or_else(|e| panic!("{e}"));
            for ep in &module.entry_points {
                check_portable(name, &ep.name, &module, &info).unwrap_or_else(|e| panic!("{e}"));
            }
        }
    }

    /// The activation and binary-op codes in every shader are Rust's, whatever the WGSL file
    /// says, and distinct.
    #[test]
    fn op_codes_are_injected_from_rust() {
        let pp = preprocess("elementwise.wgsl", &[]).unwrap();
        let all = injected();
        for (name, v) in &all {
            let line = format!("const {name}: u32 = {v}u;");
            assert!(pp.text.contains(&line), "{line} missing");
        }
        for prefix in INJECTED_PREFIXES {
            let mut codes: Vec<i64> = all
                .iter()
                .filter(|(n, _)| n.starts_with(prefix))
                .map(|(_, v)| *v)
                .collect();
            let n = codes.len();
            codes.sort_unstable();
            codes.dedup();
            assert!(n > 0 && codes.len() == n, "{prefix} codes collide");
        }
    }

    #[test]
    fn errors_point_at_file_line_and_column() {
        let e = preprocess("conv.wgsl", &[("NOPE", 1)]).err().unwrap().0;
        assert!(e.contains("NOPE"), "{e}");
        let e = preprocess("conv_io.wgsl", &[]).err().unwrap().0;
        assert!(e.contains("include-only"), "{e}");
        let pp = preprocess("conv.wgsl", &[]).unwrap();
        // Lines of the included common.wgsl map back to it, those of conv_io.wgsl to it.
        let line = pp
            .text
            .lines()
            .position(|l| l.starts_with("fn linear_wg"))
            .unwrap()
            + 1;
        assert_eq!(pp.origin(line).0, "common.wgsl");
        let line = pp
            .text
            .lines()
            .position(|l| l.starts_with("struct Params"))
            .unwrap()
            + 1;
        assert_eq!(pp.origin(line).0, "conv_io.wgsl");
        let ok = preprocess("conv.wgsl", &[("TM", 8)]).unwrap();
        assert!(ok.text.contains("const TM: u32 = 8u;"));
    }
}
