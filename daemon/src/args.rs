//! Flags every command that runs the network shares (`scvd infer`, `serve`, `demo`), with
//! one name, one meaning and one validation each, and the parsers of flag values.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::Context as _;
use scv_kernels::{InputScale, MAX_ITERS, Model};

/// The network: which weights, how many threads, how many cold iterations, at which input
/// scale.
#[derive(Debug, Clone, clap::Args)]
pub struct NetworkArgs {
    /// Model weights: a .safetensors path, or the name of a shipped model (`fast`, `accurate`);
    /// default: `$SCV_MODEL`, else `fast`.
    #[arg(long, value_name = "PATH|NAME")]
    pub model: Option<PathBuf>,
    /// Engine threads (0: the available cores; `serve` divides them among its streams).
    #[arg(long, default_value_t = 0)]
    pub threads: usize,
    /// Update iterations of a cold start (0: the model's `iters`).
    #[arg(long, default_value_t = 0)]
    pub cold_iters: usize,
    /// Run the network on the frames resized by this factor (1 to 4 in steps of 0.25), or at
    /// the scale the model file names (`model`: 1.25 for the shipped `fast`, 1.75 for
    /// `accurate`, chosen in docs/accuracy.md; 1 for a file that names none). Above 1:
    /// finer sub-pixel disparity on real images, for about the factor squared in compute and a
    /// search range of `max_disparity_px / factor` input pixels.
    #[arg(long, value_name = "model|FACTOR", default_value = "model", value_parser = parse_input_scale)]
    pub input_scale: InputScaleArg,
    /// Steps of the full-resolution sub-pixel refinement of the network's answer against the
    /// pair (docs/model.md section 9; 0 turns it off, at most 8).
    #[arg(long, default_value_t = scv_kernels::refine::DEFAULT_ITERS, value_parser = parse_refine_iters)]
    pub refine_iters: usize,
}

/// What [`NetworkArgs::load`] resolved: the loaded model and the settings to run it with.
#[derive(Debug, Clone)]
pub struct Network {
    /// The weights.
    pub model: Arc<Model>,
    /// Where they were read from.
    pub model_path: PathBuf,
    /// Iterations of a cold start, `1..=MAX_ITERS`.
    pub cold_iters: usize,
    /// The input scale to run at.
    pub input_scale: InputScale,
    /// Steps of the sub-pixel refinement (0: off).
    pub refine_iters: usize,
}

impl NetworkArgs {
    /// Loads the model `--model` names and resolves the iterations and the input scale;
    /// refuses a cold iteration count outside `1..=MAX_ITERS` by its flag.
    pub fn load(&self) -> anyhow::Result<Network> {
        let model_path = model_path(self.model.as_deref());
        let model = Arc::new(Model::load(&model_path).with_context(|| {
            format!(
                "cannot load the model {} (give one with --model or $SCV_MODEL)",
                model_path.display()
            )
        })?);
        let cold_iters = if self.cold_iters == 0 {
            model.config().iters
        } else {
            self.cold_iters
        };
        check_iters("--cold-iters", cold_iters, 1)?;
        let input_scale = self.input_scale.resolve(&model);
        Ok(Network {
            model,
            model_path,
            cold_iters,
            input_scale,
            refine_iters: self.refine_iters,
        })
    }
}

/// `--refine-iters`: a whole number of steps, `0..=refine::MAX_ITERS`.
fn parse_refine_iters(value: &str) -> Result<usize, String> {
    let max = scv_kernels::refine::MAX_ITERS;
    match value.trim().parse::<usize>() {
        Ok(n) if n <= max => Ok(n),
        _ => Err(format!(
            "{value:?} is not a number of refinement steps from 0 (off) to {max}"
        )),
    }
}

/// Refuses an iteration count outside `min..=MAX_ITERS`, naming its flag.
pub fn check_iters(flag: &str, iters: usize, min: usize) -> anyhow::Result<()> {
    anyhow::ensure!(
        (min..=MAX_ITERS).contains(&iters),
        "{flag} {iters} is out of range {min}..={MAX_ITERS}"
    );
    Ok(())
}

/// `--min-confidence`: a finite number from 0 to 1.
pub fn parse_min_confidence(value: &str) -> Result<f32, String> {
    let v: f32 = value
        .parse()
        .map_err(|_| format!("{value:?} is not a number"))?;
    if !(0.0..=1.0).contains(&v) {
        return Err(format!(
            "{value} is outside 0..=1 (a confidence is a probability)"
        ));
    }
    Ok(v)
}

/// `--input-scale`: the model's own serving scale or a given factor.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum InputScaleArg {
    /// `__metadata__["input_scale"]` of the model file (1 when absent).
    Model,
    /// This factor whatever the model says.
    Fixed(InputScale),
}

impl InputScaleArg {
    /// The scale to run `model` at.
    pub fn resolve(self, model: &Model) -> InputScale {
        match self {
            Self::Model => model.input_scale(),
            Self::Fixed(scale) => scale,
        }
    }
}

/// Refuses frame limits that the network's grid at `scale` could not hold
/// (`scv_kernels::MAX_RESIZED_SIDE_PX`): every frame the daemon accepts can then run.
pub fn check_scaled_limits(
    scale: InputScale,
    max_width: u32,
    max_height: u32,
) -> anyhow::Result<()> {
    if scale == InputScale::ONE {
        return Ok(());
    }
    let max = scv_kernels::MAX_RESIZED_SIDE_PX;
    let (w, h) = (
        scale.scaled_len(max_width as usize),
        scale.scaled_len(max_height as usize),
    );
    anyhow::ensure!(
        w <= max && h <= max,
        "--max-width {max_width} / --max-height {max_height} at input scale {scale} need a {w}x{h} \
         network grid, more than its {max} px per side: lower the limits or the input scale"
    );
    Ok(())
}

/// Parses `model` or an input scale factor (`1`, `1.25`, `1.5`, ... `4`).
pub fn parse_input_scale(value: &str) -> Result<InputScaleArg, String> {
    if value == "model" {
        return Ok(InputScaleArg::Model);
    }
    value
        .parse::<InputScale>()
        .map(InputScaleArg::Fixed)
        .map_err(|e| format!("{e}, or `model`"))
}

/// Parses `WIDTHxHEIGHT`.
pub fn parse_size(value: &str) -> Result<(u32, u32), String> {
    let (w, h) = value
        .split_once(['x', 'X'])
        .ok_or_else(|| format!("{value:?} is not WIDTHxHEIGHT"))?;
    let parse = |s: &str| {
        s.trim()
            .parse::<u32>()
            .ok()
            .filter(|&v| v > 0)
            .ok_or_else(|| format!("{value:?} is not WIDTHxHEIGHT with positive sizes"))
    };
    Ok((parse(w)?, parse(h)?))
}

/// The weights a `--model` argument names: a path as given, or for a bare name without a
/// directory or extension (`fast`, `accurate`) the shipped `models/<name>.safetensors`; with no
/// argument `$SCV_MODEL`, else the shipped `fast`.
pub fn model_path(arg: Option<&Path>) -> PathBuf {
    match arg {
        Some(p) if is_model_name(p) => shipped_model_path(&p.to_string_lossy()),
        Some(p) => p.to_path_buf(),
        None => match std::env::var_os("SCV_MODEL") {
            Some(path) => PathBuf::from(path),
            None => shipped_model_path("fast"),
        },
    }
}

/// A bare name (`fast`): one component, no extension, not an existing file.
fn is_model_name(p: &Path) -> bool {
    p.components().count() == 1 && p.extension().is_none() && !p.exists()
}

/// `models/<name>.safetensors` next to the installation (`<exe>/../../models`, for
/// `target/release/scvd`), else in the source tree `cargo run` runs it from
/// (`CARGO_MANIFEST_DIR` of this run), else in the one the binary was built from.
pub fn shipped_model_path(name: &str) -> PathBuf {
    let file = format!("models/{name}.safetensors");
    let mut candidates = Vec::new();
    if let Ok(exe) = std::env::current_exe() {
        for up in exe.ancestors().skip(1).take(4) {
            candidates.push(up.join(&file));
        }
    }
    if let Some(dir) = std::env::var_os("CARGO_MANIFEST_DIR") {
        candidates.push(PathBuf::from(dir).join("..").join(&file));
    }
    let source_tree = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("..")
        .join(&file);
    candidates
        .into_iter()
        .find(|p| p.exists())
        .unwrap_or(source_tree)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_bare_model_name_is_a_shipped_model_and_a_path_stays_a_path() {
        let accurate = model_path(Some(Path::new("accurate")));
        assert!(
            accurate.ends_with("models/accurate.safetensors"),
            "{}",
            accurate.display()
        );
        assert_eq!(
            model_path(Some(Path::new("w/my.safetensors"))),
            PathBuf::from("w/my.safetensors")
        );
        assert_eq!(
            model_path(Some(Path::new("my.safetensors"))),
            PathBuf::from("my.safetensors")
        );
    }

    /// Frame limits the network grid cannot hold at the input scale are refused at start,
    /// naming the flags; `model` and factors parse, other text is refused by name.
    #[test]
    fn input_scale_arguments_and_limits() {
        assert_eq!(parse_input_scale("model"), Ok(InputScaleArg::Model));
        assert_eq!(
            parse_input_scale("1.5"),
            Ok(InputScaleArg::Fixed("1.5".parse().unwrap()))
        );
        let err = parse_input_scale("1.1").unwrap_err();
        assert!(err.contains("\"1.1\"") && err.contains("`model`"), "{err}");
        check_scaled_limits(InputScale::ONE, 100_000, 100_000).unwrap();
        check_scaled_limits(InputScale::TWO, 4096, 4096).unwrap();
        let err = check_scaled_limits(InputScale::MAX, 4096, 480)
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("--max-width 4096") && err.contains("16384x1920"),
            "{err}"
        );
    }
}
