//! Model tests of the numerics: presets, the GMM by hand, gradients by finite differences, the folded attention.

use candle_core::{DType, Device, Tensor};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::*;
use crate::harmonize::{HarmonizeConfig, Harmonizer};

// ---------------------------------------------------------------- presets

#[test]
fn presets_match_the_appendix_and_notes() {
    let p = ModelConfig::paper();
    assert_eq!((p.d_model, p.spatial_layers, p.spatial_heads, p.temporal_layers, p.temporal_heads), (256, 8, 4, 8, 4));
    assert_eq!((p.dropout, p.mixtures, p.history_steps), (0.1, 25, 20));
    let c = ModelConfig::cpu();
    assert_eq!((c.d_model, c.spatial_layers, c.temporal_layers, c.spatial_heads, c.mixtures), (64, 2, 2, 4, 25));
    let t = ModelConfig::tiny();
    assert_eq!((t.d_model, t.spatial_layers, t.temporal_layers, t.spatial_heads, t.mixtures), (32, 1, 1, 2, 25));
    for name in ModelConfig::PRESETS {
        ModelConfig::preset(name).unwrap().validate().unwrap();
    }
    // The paper preset builds (its weights only; no forward pass here).
    let (_, varmap) = PhaseShift::init(&p, 0, DType::F32, &Device::Cpu).unwrap();
    let params: usize = varmap.all_vars().iter().map(|v| v.elem_count()).sum();
    assert!(params > 4_000_000, "{params}");
}

// ---------------------------------------------------------------- GMM

#[test]
fn gmm_nll_matches_a_hand_computed_two_mode_value() {
    let dev = Device::Cpu;
    // Row 0: π = (1/4, 3/4); mode 1 N((0,0), I); mode 2 N((1,0), diag(2², 1²)); x = (1, 1).
    // Row 1: a single dominant mode N((0.5, −0.5), diag(e^{-1}, 1)); x = (0.5, 0.5).
    // Row 2: garbage, masked out.
    let logits = Tensor::new(&[[0.0f64, 3f64.ln()], [20.0, 0.0], [5.0, -3.0]], &dev).unwrap();
    let mu = Tensor::new(&[[[0.0f64, 0.0], [1.0, 0.0]], [[0.5, -0.5], [9.0, 9.0]], [[7.0, 7.0], [7.0, 7.0]]], &dev).unwrap();
    let log_sigma = Tensor::new(&[[[0.0f64, 0.0], [2f64.ln(), 0.0]], [[-0.5, 0.0], [0.0, 0.0]], [[3.0, 3.0], [-5.0, -5.0]]], &dev).unwrap();
    let gmm = Gmm { logits, mu, log_sigma };
    let x = Tensor::new(&[[1.0f64, 1.0], [0.5, 0.5], [0.0, 0.0]], &dev).unwrap();
    let mask = Tensor::new(&[1.0f64, 1.0, 0.0], &dev).unwrap();
    let pi = std::f64::consts::PI;
    let p0 = 0.25 * (-1.0f64).exp() / (2.0 * pi) + 0.75 * (-0.5f64).exp() / (4.0 * pi);
    // Row 1: weight of mode 1 = 1/(1+e^-20); N = exp(−½·(1/e^{-1})·0 − ½·1) / (2π e^{-0.5}).
    let w1 = 1.0 / (1.0 + (-20.0f64).exp());
    let n1 = (-0.5f64).exp() / (2.0 * pi * (-0.5f64).exp());
    let n2 = (-0.5 * (8.5f64.powi(2) + 8.5f64.powi(2))).exp() / (2.0 * pi);
    let p1 = w1 * n1 + (1.0 - w1) * n2;
    let expected = -(p0.ln() + p1.ln()) / 2.0;
    let nll = scalar(&gmm.nll(&x, &mask).unwrap());
    assert!((nll - expected).abs() < 1e-12, "{nll} vs {expected}");
    let host = gmm.to_host().unwrap();
    assert!((host.log_prob(0, [1.0, 1.0]) - p0.ln()).abs() < 1e-6);
    // Sampling follows the weights: row 0 draws mode 2 three times in four.
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let draws = 20_000;
    let second = (0..draws).filter(|_| host.sample(0, &mut rng).0 == 1).count() as f64 / draws as f64;
    assert!((second - 0.75).abs() < 0.02, "{second}");
    let mean_x: f64 = (0..draws).map(|_| host.sample(1, &mut rng).1[0]).sum::<f64>() / draws as f64;
    assert!((mean_x - 0.5).abs() < 0.02, "{mean_x}");
}

// ---------------------------------------------------------------- gradients

#[test]
fn loss_gradient_matches_finite_differences() {
    let s = site(5);
    let h = Harmonizer::new(&s.recording, &s.map, HarmonizeConfig::default());
    let cfg = ModelConfig { d_model: 8, ..ModelConfig::tiny() };
    let ws = windows(&h, &s.recording, cfg.history_steps + 3, 37, |_| true);
    let ws: Vec<_> = ws.into_iter().step_by(7).take(3).collect();
    assert_eq!(ws.len(), 3);
    let (model, varmap) = PhaseShift::init(&cfg, 3, DType::F64, &Device::Cpu).unwrap();
    let b = batch(&ws, &cfg, DType::F64);
    let loss = model.loss(&b, &mut Mode::Eval).unwrap();
    let grads = loss.backward().unwrap();
    let vars = varmap.data().lock().unwrap().clone();
    let names = [
        "head.params.weight",
        "head.logits.bias",
        "temporal.layer0.attention.k.weight",
        "temporal.rpe_in.weight",
        "temporal.layer0.norm1.weight",
        "spatial.layer0.attention.q.weight",
        "spatial.layer0.ffn_in.weight",
        "spatial.phi_agent.weight",
        "spatial.pose_lane.weight",
        "spatial.pose_neighbor.bias",
    ];
    let eps = 1e-6;
    let mut checked = 0;
    for name in names {
        let var = vars.get(name).unwrap_or_else(|| panic!("no variable {name}"));
        let g = grads.get(var.as_tensor()).unwrap_or_else(|| panic!("no gradient for {name}"));
        let g: Vec<f64> = g.flatten_all().unwrap().to_vec1().unwrap();
        let original = var.as_tensor().copy().unwrap();
        let values: Vec<f64> = original.flatten_all().unwrap().to_vec1().unwrap();
        for i in [0, values.len() / 2, values.len() - 1] {
            let at = |delta: f64| {
                let mut v = values.clone();
                v[i] += delta;
                var.set(&Tensor::from_vec(v, original.shape(), &Device::Cpu).unwrap()).unwrap();
                scalar(&model.loss(&b, &mut Mode::Eval).unwrap())
            };
            let fd = (at(eps) - at(-eps)) / (2.0 * eps);
            var.set(&original).unwrap();
            assert!((fd - g[i]).abs() <= 1e-6 + 1e-4 * fd.abs(), "{name}[{i}]: backprop {} vs finite difference {fd}", g[i]);
            checked += usize::from(fd.abs() > 1e-8);
        }
    }
    assert!(checked >= 15, "only {checked} non-zero gradients checked");
}

// ---------------------------------------------------------------- attention

/// The folded attention equals the textbook one (project every key and value, then
/// softmax(q kᵀ/√d_h + bias) v per head), forward and backward, in f32 and f64.
#[test]
fn folded_attention_equals_projected_attention() {
    for dtype in [DType::F64, DType::F32] {
        folded_attention_case(dtype);
    }
}

fn folded_attention_case(dtype: DType) {
    use candle_nn::{Module, VarBuilder};
    let (m, s, d, heads) = (5, 7, 8, 2);
    let varmap = candle_nn::VarMap::new();
    let vb = VarBuilder::from_varmap(&varmap, dtype, &Device::Cpu);
    let attention = crate::model::phaseshift::Attention::load(vb.pp("a"), d, heads).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    let random = |shape: &[usize], rng: &mut ChaCha8Rng| {
        let n = shape.iter().product();
        let values: Vec<f64> = (0..n).map(|_| rng.random_range(-1.0..1.0)).collect();
        Tensor::from_vec(values, shape, &Device::Cpu).unwrap().to_dtype(dtype).unwrap()
    };
    for var in varmap.all_vars() {
        var.set(&(random(var.dims(), &mut rng) * 0.5).unwrap()).unwrap();
    }
    let query = candle_core::Var::from_tensor(&random(&[m, d], &mut rng)).unwrap();
    let kv = candle_core::Var::from_tensor(&random(&[m, s, d], &mut rng)).unwrap();
    let weights = random(&[m, d], &mut rng);
    let mut bias = vec![0.0f64; m * s];
    bias[3] = -1e9;
    bias[s + 1] = -1e9;
    let bias = Tensor::from_vec(bias, (m, s), &Device::Cpu).unwrap().to_dtype(dtype).unwrap();
    let got = attention.forward(query.as_tensor(), kv.as_tensor(), &bias, &Mode::Eval).unwrap();

    let vars = varmap.data().lock().unwrap();
    let lin = |name: &str| {
        candle_nn::Linear::new(
            vars[&format!("a.{name}.weight")].as_tensor().clone(),
            Some(vars[&format!("a.{name}.bias")].as_tensor().clone()),
        )
    };
    let (q, k, v, o) = (lin("q"), lin("k"), lin("v"), lin("o"));
    let dh = d / heads;
    let flat = kv.as_tensor().reshape((m * s, d)).unwrap();
    let qp = q.forward(query.as_tensor()).unwrap().reshape((m, 1, heads, dh)).unwrap();
    let kp = k.forward(&flat).unwrap().reshape((m, s, heads, dh)).unwrap();
    let vp = v.forward(&flat).unwrap().reshape((m, s, heads, dh)).unwrap();
    let scores = (kp.broadcast_mul(&qp).unwrap().sum(3).unwrap() / (dh as f64).sqrt()).unwrap();
    let scores = scores.broadcast_add(&bias.unsqueeze(2).unwrap()).unwrap();
    let p = candle_nn::ops::softmax(&scores, 1).unwrap().unsqueeze(3).unwrap();
    let reference = vp.broadcast_mul(&p).unwrap().sum(1).unwrap().reshape((m, d)).unwrap();
    let want = o.forward(&reference).unwrap();
    let tol = if dtype == DType::F32 { 1e-4 } else { 1e-10 };
    let close = |a: &Tensor, b: &Tensor, what: &str| {
        let a: Vec<f64> = a.to_dtype(DType::F64).unwrap().flatten_all().unwrap().to_vec1().unwrap();
        let b: Vec<f64> = b.to_dtype(DType::F64).unwrap().flatten_all().unwrap().to_vec1().unwrap();
        for (x, y) in a.iter().zip(&b) {
            assert!((x - y).abs() < tol * (1.0 + y.abs()), "{dtype:?} {what}: folded {x} vs projected {y}");
        }
    };
    close(&got, &want, "output");
    let g_got = (&got * &weights).unwrap().sum_all().unwrap().backward().unwrap();
    let g_want = (&want * &weights).unwrap().sum_all().unwrap().backward().unwrap();
    for (name, t) in [("query", query.as_tensor()), ("kv", kv.as_tensor())] {
        close(g_got.get(t).unwrap(), g_want.get(t).unwrap(), name);
    }
    for name in ["q.weight", "k.weight", "v.weight", "v.bias", "o.weight"] {
        let t = vars[&format!("a.{name}")].as_tensor();
        close(g_got.get(t).unwrap(), g_want.get(t).unwrap(), name);
    }
}
