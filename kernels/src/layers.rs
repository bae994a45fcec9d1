//! The network's tensors by layer (docs/model.md "Tensors"): the one place their names and
//! shapes are spelled. [`Layers::new`] asks a [`Vars`] for each; over a [`Model`] it hands out
//! the values (the engine's packing, the reference), over a [`ShapeList`] the list of names and
//! shapes a configuration needs (the validation of a weights file).

use crate::weights::{ShapeList, TensorSource, Vars};
use crate::{Model, ModelConfig, WeightsError};

/// A `kernel x kernel` convolution: `weight [out_channels][in_channels][kernel][kernel]` (PyTorch
/// layout), `bias [out_channels]`.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Conv<T> {
    pub(crate) weight: T,
    pub(crate) bias: T,
    pub(crate) out_channels: usize,
    pub(crate) in_channels: usize,
    pub(crate) kernel: usize,
}

/// One residual block of the encoder's trunk.
#[derive(Debug, Clone, Copy)]
pub(crate) struct ResBlock<T> {
    pub(crate) conv1: Conv<T>,
    pub(crate) conv2: Conv<T>,
}

/// The three gates of the GRU, each over `[h, motion features, D, context]`.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Gru<T> {
    pub(crate) z: Conv<T>,
    pub(crate) r: Conv<T>,
    pub(crate) q: Conv<T>,
}

/// Every tensor of the network.
#[derive(Debug, Clone)]
pub(crate) struct Layers<T> {
    /// `enc.stem`, 3x3 stride 2 over the RGB input.
    pub(crate) stem: Conv<T>,
    /// `enc.down`, 3x3 stride 2.
    pub(crate) down: Conv<T>,
    /// `enc.res{i}`.
    pub(crate) res: Vec<ResBlock<T>>,
    /// `enc.head`, the 1x1 feature head.
    pub(crate) head: Conv<T>,
    /// `ctx.conv`, 1x1: `Hc` initial-state channels, then `Cc` context channels.
    pub(crate) context: Conv<T>,
    /// `upd.corr`, 1x1 over the encoded displacement features.
    pub(crate) corr: Conv<T>,
    /// `upd.motion`, 3x3 over `[c, D]`.
    pub(crate) motion: Conv<T>,
    /// `upd.gru.{z,r,q}`.
    pub(crate) gru: Gru<T>,
    /// `upd.head1`.
    pub(crate) head1: Conv<T>,
    /// `upd.head2`, the disparity update.
    pub(crate) head2: Conv<T>,
    /// `up.conv1`.
    pub(crate) up1: Conv<T>,
    /// `up.conv2`, the 144 convex-upsampling mask logits.
    pub(crate) up2: Conv<T>,
    /// `cost.log_scale`, shape `[1]`: the log of the cost volume's scale.
    pub(crate) log_scale: T,
}

impl<'s, S: TensorSource<'s>> Vars<'s, S> {
    /// The convolution of this scope: `weight [out_channels][in_channels][kernel][kernel]`, then
    /// `bias [out_channels]`.
    fn conv(
        &self,
        out_channels: usize,
        in_channels: usize,
        kernel: usize,
    ) -> Result<Conv<S::Tensor>, S::Error> {
        Ok(Conv {
            weight: self.get("weight", &[out_channels, in_channels, kernel, kernel])?,
            bias: self.get("bias", &[out_channels])?,
            out_channels,
            in_channels,
            kernel,
        })
    }
}

impl<T> Layers<T> {
    /// Asks `vars` for every tensor of a `cfg` network, in a fixed order.
    pub(crate) fn new<'s, S>(cfg: &ModelConfig, vars: &Vars<'s, S>) -> Result<Self, S::Error>
    where
        S: TensorSource<'s, Tensor = T>,
    {
        let c = cfg;
        let (t, hc, cc, m) = (
            c.trunk_channels,
            c.hidden_channels,
            c.context_channels,
            c.motion_channels,
        );
        let (enc, upd) = (vars.pp("enc"), vars.pp("upd"));
        let stem = enc.pp("stem").conv(c.stem_channels, 3, 3)?;
        let down = enc.pp("down").conv(t, c.stem_channels, 3)?;
        let res = (0..c.res_blocks)
            .map(|i| {
                let block = enc.pp(format_args!("res{i}"));
                Ok(ResBlock {
                    conv1: block.pp("conv1").conv(t, t, 3)?,
                    conv2: block.pp("conv2").conv(t, t, 3)?,
                })
            })
            .collect::<Result<_, _>>()?;
        let head = enc.pp("head").conv(c.feature_channels, t, 1)?;
        let context = vars.pp("ctx").pp("conv").conv(hc + cc, t, 1)?;
        let corr = upd.pp("corr").conv(m, c.corr_channels(), 1)?;
        let motion = upd.pp("motion").conv(m - 1, m + 1, 3)?;
        let gru = upd.pp("gru");
        let gate = |name: &str| gru.pp(name).conv(hc, hc + m + cc, c.gru_kernel);
        let gru = Gru {
            z: gate("z")?,
            r: gate("r")?,
            q: gate("q")?,
        };
        Ok(Self {
            stem,
            down,
            res,
            head,
            context,
            corr,
            motion,
            gru,
            head1: upd.pp("head1").conv(c.head_channels, hc, 3)?,
            head2: upd.pp("head2").conv(1, c.head_channels, 3)?,
            up1: vars.pp("up").pp("conv1").conv(c.upsample_channels, hc, 3)?,
            up2: vars
                .pp("up")
                .pp("conv2")
                .conv(144, c.upsample_channels, 1)?,
            log_scale: vars.pp("cost").get("log_scale", &[1])?,
        })
    }
}

impl<'m> Layers<&'m [f32]> {
    /// The tensors of `model`, in place; an error names a tensor its configuration needs that
    /// it lacks or holds at another shape.
    pub(crate) fn of_model(model: &'m Model) -> Result<Self, WeightsError> {
        Self::new(model.config(), &Vars::new(model))
    }

    /// `exp(cost.log_scale)`, the scale of the cost volume.
    pub(crate) fn cost_scale(&self) -> f32 {
        // The accessor checked the shape `[1]`.
        self.log_scale[0].exp()
    }
}

/// Every tensor of a `cfg` network with its shape, in the order [`Layers::new`] asks for them.
pub(crate) fn tensor_shapes(cfg: &ModelConfig) -> Vec<(String, Vec<usize>)> {
    let list = ShapeList::default();
    let Ok(_) = Layers::new(cfg, &Vars::new(&list));
    list.into_shapes()
}

#[cfg(test)]
mod tests {
    use super::{Layers, tensor_shapes};
    use crate::testing::synthetic_model_bytes;
    use crate::weights::Vars;
    use crate::{Model, ModelConfig, WeightsError};

    fn model(cfg: &ModelConfig) -> Model {
        let bytes = synthetic_model_bytes(cfg, 3);
        Model::from_bytes(&bytes, "layers.safetensors").unwrap()
    }

    #[test]
    fn shapes_are_spelled_by_scope() {
        let shapes = tensor_shapes(&ModelConfig::ACCURATE);
        let find = |name: &str| {
            shapes
                .iter()
                .find(|(n, _)| n == name)
                .map(|(_, s)| s.clone())
        };
        assert_eq!(find("enc.stem.weight"), Some(vec![24, 3, 3, 3]));
        assert_eq!(find("enc.res1.conv2.weight"), Some(vec![48, 48, 3, 3]));
        assert_eq!(find("upd.gru.q.weight"), Some(vec![48, 144, 1, 1]));
        assert_eq!(find("up.conv2.bias"), Some(vec![144]));
        assert_eq!(find("cost.log_scale"), Some(vec![1]));
        assert_eq!(
            shapes.first().map(|s| s.0.as_str()),
            Some("enc.stem.weight")
        );
        assert_eq!(shapes.last().map(|s| s.0.as_str()), Some("cost.log_scale"));
    }

    #[test]
    fn a_model_hands_out_every_layer_in_place() {
        let cfg = ModelConfig::FAST;
        let m = model(&cfg);
        let layers = Layers::of_model(&m).unwrap();
        assert_eq!(layers.res.len(), cfg.res_blocks);
        assert_eq!(
            layers.gru.r.weight,
            m.tensor_data("upd.gru.r.weight").unwrap()
        );
        assert_eq!(layers.cost_scale(), 10.0_f32.ln().exp());
    }

    #[test]
    fn a_wrong_shape_or_name_is_an_error_naming_the_tensor() {
        let m = model(&ModelConfig::FAST);
        let head = Vars::new(&m).pp("enc").pp("head");
        let err = head.get("weight", &[32, 32, 3, 3]).unwrap_err();
        assert!(
            matches!(&err, WeightsError::Shape { name, expected, found, .. }
                if name == "enc.head.weight" && expected == &vec![32, 32, 3, 3]
                    && found == &vec![32, 32, 1, 1]),
            "{err}"
        );
        assert!(err.to_string().contains("layers.safetensors"), "{err}");
        let err = head.pp("extra").get("bias", &[7]).unwrap_err();
        assert!(
            matches!(&err, WeightsError::Missing { name, expected, .. }
                if name == "enc.head.extra.bias" && expected == &vec![7]),
            "{err}"
        );
    }
}
