use super::*;

/// The stride-2 path used where candle's stride-2 backward is wrong (output height
/// and width of different parity): forward equal to candle's stride-2 conv, input
/// and weight gradients equal to central finite differences.
#[test]
fn stride2_conv_with_mixed_parity_is_exact() {
    let dev = Device::Cpu;
    let mut bld = Builder::new(&WeightSource::Formula, DType::F64, &dev).unwrap();
    let conv = Conv::new(&mut bld, "c", 2, 3, 3, 2, 1, false).unwrap();
    let (h, w) = (6usize, 8usize); // output 3×4
    let xv: Vec<f64> = (0..2 * h * w).map(|i| ((i as f64) * 0.31).sin()).collect();
    let x = Var::from_vec(xv.clone(), (1, 2, h, w), &dev).unwrap();
    let y = conv.forward(x.as_tensor()).unwrap();
    assert_eq!(y.dims(), &[1, 3, 3, 4]);
    let native = x.as_tensor().conv2d(conv.w.as_tensor(), 1, 2, 1, 1).unwrap();
    let d = y.sub(&native).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f64>().unwrap();
    assert!(d < 1e-14, "forward differs by {d}");
    let wts: Vec<f64> = (0..36).map(|i| ((i as f64) * 0.7).cos()).collect();
    let wt = Tensor::from_vec(wts, (1, 3, 3, 4), &dev).unwrap();
    let loss = |xt: &Tensor, k: &Tensor| -> f64 {
        let c = Conv { w: Var::from_tensor(k).unwrap(), b: None, stride: 2, pad: 1 };
        c.forward(xt).unwrap().mul(&wt).unwrap().sum_all().unwrap().to_scalar::<f64>().unwrap()
    };
    let g = y.mul(&wt).unwrap().sum_all().unwrap().backward().unwrap();
    let gx = g.get(&x).unwrap().flatten_all().unwrap().to_vec1::<f64>().unwrap();
    let gw = g.get(&conv.w).unwrap().flatten_all().unwrap().to_vec1::<f64>().unwrap();
    let k = conv.w.as_tensor().clone();
    let eps = 1e-6;
    for i in (0..xv.len()).step_by(5) {
        let (mut p, mut m) = (xv.clone(), xv.clone());
        p[i] += eps;
        m[i] -= eps;
        let tp = Tensor::from_vec(p, (1, 2, h, w), &dev).unwrap();
        let tm = Tensor::from_vec(m, (1, 2, h, w), &dev).unwrap();
        let fd = (loss(&tp, &k) - loss(&tm, &k)) / (2.0 * eps);
        assert!((fd - gx[i]).abs() < 1e-7, "dx[{i}]: fd {fd} vs {}", gx[i]);
    }
    let kv = k.flatten_all().unwrap().to_vec1::<f64>().unwrap();
    for i in (0..kv.len()).step_by(4) {
        let (mut p, mut m) = (kv.clone(), kv.clone());
        p[i] += eps;
        m[i] -= eps;
        let kp = Tensor::from_vec(p, k.dims(), &dev).unwrap();
        let km = Tensor::from_vec(m, k.dims(), &dev).unwrap();
        let fd = (loss(x.as_tensor(), &kp) - loss(x.as_tensor(), &km)) / (2.0 * eps);
        assert!((fd - gw[i]).abs() < 1e-7, "dw[{i}]: fd {fd} vs {}", gw[i]);
    }
}

#[test]
fn activations_are_exact_and_prelu_slope_gets_its_gradient() {
    let dev = Device::Cpu;
    let x = Var::from_vec(vec![-2.0f64, -0.5, 0.0, 1.5], 4, &dev).unwrap();
    let a = Var::from_vec(vec![0.9f64], 1, &dev).unwrap();
    let y = ops::prelu(x.as_tensor(), a.as_tensor()).unwrap();
    assert_eq!(y.to_vec1::<f64>().unwrap(), vec![-1.8, -0.45, 0.0, 1.5]);
    let g = y.sum_all().unwrap().backward().unwrap();
    assert_eq!(g.get(&a).unwrap().to_vec1::<f64>().unwrap(), vec![-2.5]);
    assert_eq!(g.get(&x).unwrap().to_vec1::<f64>().unwrap(), vec![0.9, 0.9, 0.9, 1.0]);
    let l = ops::leaky_relu(x.as_tensor(), 0.2).unwrap();
    assert_eq!(l.to_vec1::<f64>().unwrap(), vec![-2.0 * 0.2, -0.5 * 0.2, 0.0, 1.5]);
    let r = ops::relu(x.as_tensor()).unwrap();
    let g = r.sum_all().unwrap().backward().unwrap();
    // PyTorch: ReLU gradient 0 at exactly 0
    assert_eq!(g.get(&x).unwrap().to_vec1::<f64>().unwrap(), vec![0.0, 0.0, 0.0, 1.0]);
}
