//! `runtime::tune` in a process of its own (it sets an environment variable, so it must not
//! share a test binary with tests that read the environment concurrently).

use candle_core::{Device, Tensor};

#[test]
fn tune_shrinks_candles_pool_once_and_ops_still_work() {
    if std::env::var_os("CANDLE_NUM_THREADS").is_some() {
        eprintln!("CANDLE_NUM_THREADS is set by the caller; tune must leave it alone");
        let before = std::env::var_os("CANDLE_NUM_THREADS");
        assert!(!apr_sparse::runtime::tune().candle_pool);
        assert_eq!(std::env::var_os("CANDLE_NUM_THREADS"), before);
        return;
    }
    let t = apr_sparse::runtime::tune();
    assert!(t.candle_pool);
    assert_eq!(std::env::var("CANDLE_NUM_THREADS").as_deref(), Ok("1"));
    // A second call finds the variable set and changes nothing.
    assert!(!apr_sparse::runtime::tune().candle_pool);
    // An element-wise op above candle's parallel threshold (64k elements) runs inline.
    let n = 1 << 18;
    let a = Tensor::arange(0f32, n as f32, &Device::Cpu).unwrap();
    let s = (&a + &a)
        .unwrap()
        .sum_all()
        .unwrap()
        .to_scalar::<f32>()
        .unwrap();
    let expect = (n as f64 - 1.0) * n as f64;
    assert!(
        ((s as f64) - expect).abs() / expect < 1e-5,
        "{s} vs {expect}"
    );
}
