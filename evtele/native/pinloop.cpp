// evtele._pinloop: a rollout's loop over knots in C++ (see evtele/native/__init__.py).
//
// Python's loop over knots calls pinocchio.aba (or computeABADerivatives) and the
// compiled knot kernel once per knot; the binding's argument conversion is about
// half of each call. Here one Python call runs the whole loop: per knot, the same
// Pinocchio algorithm on the same Model/Data, then knot(): the arithmetic of
// evtele.control._kernels.euler_knot, operation for operation in the same order,
// read from the same table of addresses (compiled without FMA contraction, as numba
// compiles), so every number is the same (tests/test_native.py compares the bits).
#include <boost/python.hpp>
#include <pinocchio/multibody.hpp>
#include <pinocchio/algorithm/aba.hpp>
#include <pinocchio/algorithm/aba-derivatives.hpp>

#include <cmath>

namespace bp = boost::python;
typedef pinocchio::Model Model;
typedef pinocchio::Data Data;
typedef Eigen::Ref<const Eigen::VectorXd> ConstRef;

// The table of euler_knot (evtele/control/_kernels.py, TAB_*): addresses, then sizes.
enum {
  TAB_XS, TAB_US, TAB_F, TAB_R, TAB_LOHI, TAB_DDQ, TAB_DQ, TAB_DV, TAB_MINV, TAB_FX,
  TAB_FU, TAB_GAPS, TAB_SCALARS, TAB_T, TAB_NX, TAB_NU, TAB_NV, TAB_CLIP, TAB_SIZE
};

static inline double* f64(long long addr) { return reinterpret_cast<double*>(addr); }

// euler_knot(t, tab): euler_jacobians (with Fx), then euler_post or euler_post_gap, whose
// last step is affine_input(t + 1). Arrays are C-contiguous: a[i, j] = a[i * cols + j].
static void knot(long long t, const long long* tab) {
  const long long T = tab[TAB_T], nx = tab[TAB_NX], nu = tab[TAB_NU], nv = tab[TAB_NV];
  const long long nq = nx - nv;
  const bool clip = tab[TAB_CLIP] != 0;
  const double* sc = f64(tab[TAB_SCALARS]);
  const double dt = sc[0], c = sc[1];
  double* xs = f64(tab[TAB_XS]);
  double* us = f64(tab[TAB_US]);
  const double* F = f64(tab[TAB_F]);
  const double* r = f64(tab[TAB_R]);
  const double* lohi = f64(tab[TAB_LOHI]);
  const double* ddq = f64(tab[TAB_DDQ]);
  if (tab[TAB_FX] != 0) {  // euler_step_jacobians(dt, da_dq, da_dv, minv, Fx[t], Fu[t])
    const double* da_dq = f64(tab[TAB_DQ]);  // [nv, nq]
    const double* da_dv = f64(tab[TAB_DV]);  // [nv, nv]
    const double* minv = f64(tab[TAB_MINV]);  // [nv, nv]
    double* Fx = f64(tab[TAB_FX]) + t * nx * nx;
    double* Fu = f64(tab[TAB_FU]) + t * nx * nu;
    for (long long i = 0; i < nv; ++i) {
      for (long long j = 0; j < nq; ++j) Fx[(nq + i) * nx + j] = dt * da_dq[i * nq + j];
      for (long long j = 0; j < nv; ++j) Fx[(nq + i) * nx + nq + j] = dt * da_dv[i * nv + j];
      Fx[(nq + i) * nx + nq + i] += 1.0;
      for (long long j = 0; j < nv; ++j) Fu[(nq + i) * nu + j] = dt * minv[i * nv + j];
    }
    for (long long i = 0; i < nq; ++i) {
      for (long long j = 0; j < nq + nv; ++j) Fx[i * nx + j] = dt * Fx[(nq + i) * nx + j];
      Fx[i * nx + i] += 1.0;
      for (long long j = 0; j < nv; ++j) Fu[i * nu + j] = dt * Fu[(nq + i) * nu + j];
    }
  }
  double* x0 = xs + t * nx;
  double* x1 = x0 + nx;
  for (long long i = 0; i < nv; ++i) x1[nq + i] = x0[nq + i] + dt * ddq[i];
  for (long long i = 0; i < nq; ++i) x1[i] = x0[i] + dt * x1[nq + i];
  if (tab[TAB_GAPS] != 0) {
    const double* g = f64(tab[TAB_GAPS]) + (t + 1) * nx;
    for (long long i = 0; i < nx; ++i) x1[i] -= c * g[i];
  }
  if (t + 1 < T) {  // affine_input(t + 1, ...)
    const double* Ft = F + (t + 1) * nu * nx;
    const double* rt = r + (t + 1) * nu;
    double* ut = us + (t + 1) * nu;
    for (long long j = 0; j < nu; ++j) {
      double s = rt[j];
      for (long long i = 0; i < nx; ++i) s += Ft[j * nx + i] * x1[i];
      if (clip) {
        if (s < lohi[j])
          s = lohi[j];
        else if (s > lohi[nu + j])
          s = lohi[nu + j];
      }
      ut[j] = s;
    }
  }
}

static PyObject* rollout(PyObject*, PyObject* args) {
  PyObject *model_obj, *data_obj;
  long long T, nq, nv, nx, nu, xs_addr, us_addr, tab_addr;
  int jac;
  if (!PyArg_ParseTuple(args, "OOLLLLLLLLp", &model_obj, &data_obj, &T, &nq, &nv, &nx, &nu,
                        &xs_addr, &us_addr, &tab_addr, &jac))
    return nullptr;
  bp::object mo{bp::handle<>(bp::borrowed(model_obj))};
  bp::object dobj{bp::handle<>(bp::borrowed(data_obj))};
  bp::extract<const Model&> em(mo);
  bp::extract<Data&> ed(dobj);
  if (!em.check() || !ed.check()) {
    PyErr_SetString(PyExc_TypeError, "rollout: give a pinocchio.Model and a pinocchio.Data");
    return nullptr;
  }
  const Model& model = em();
  Data& data = ed();
  const long long* tab = reinterpret_cast<const long long*>(tab_addr);
  if (model.nq != nq || model.nv != nv || nx != nq + nv || nu != nv || tab[TAB_T] < T ||
      tab[TAB_NX] != nx || tab[TAB_NU] != nu || tab[TAB_NV] != nv ||
      (jac && (tab[TAB_FX] == 0 || tab[TAB_FU] == 0)) ||
      f64(tab[TAB_DDQ]) != data.ddq.data() || f64(tab[TAB_DQ]) != data.ddq_dq.data() ||
      f64(tab[TAB_DV]) != data.ddq_dv.data() || f64(tab[TAB_MINV]) != data.Minv.data()) {
    PyErr_SetString(PyExc_ValueError,
                    "rollout: the sizes or the Data's buffers do not match the table");
    return nullptr;
  }
  const double* xs = reinterpret_cast<const double*>(xs_addr);
  const double* us = reinterpret_cast<const double*>(us_addr);
  Py_BEGIN_ALLOW_THREADS
  for (long long t = 0; t < T; ++t) {
    Eigen::Map<const Eigen::VectorXd> q(xs + t * nx, nq), v(xs + t * nx + nq, nv),
        u(us + t * nu, nv);
    ConstRef qr(q), vr(v), ur(u);
    if (jac)
      pinocchio::computeABADerivatives(model, data, qr, vr, ur);
    else
      pinocchio::aba(model, data, qr, vr, ur, pinocchio::Convention::LOCAL);
    knot(t, tab);
  }
  Py_END_ALLOW_THREADS
  Py_RETURN_NONE;
}


// ekf_predict: ExtendedKalmanFilter.predict's fast path (evtele/estimation/ekf.py) in one
// call: computeABADerivatives at the mean, then evtele._linalg.ekf_time_update operation
// for operation: euler_step_with_jacobians (the Jacobians as in knot() above), then
// propagate_cov, whose T = Fx P goes through the same BLAS dgemm call numba's matmul makes
// (scipy's cython_blas dgemm, arguments as numba passes them for C-contiguous operands).
typedef void (*dgemm_t)(const char*, const char*, const int*, const int*, const int*,
                        const double*, const double*, const int*, const double*, const int*,
                        const double*, double*, const int*);

struct Buffers {
  Py_buffer b[11];
  int n = 0;
  ~Buffers() {
    for (int i = 0; i < n; ++i) PyBuffer_Release(&b[i]);
  }
  // a C-contiguous buffer of exactly `count` doubles (writable if asked)
  double* get(PyObject* o, Py_ssize_t count, bool writable) {
    Py_buffer* v = &b[n];
    if (PyObject_GetBuffer(o, v, writable ? PyBUF_WRITABLE | PyBUF_C_CONTIGUOUS
                                          : PyBUF_C_CONTIGUOUS) != 0)
      return nullptr;
    ++n;
    if (v->len != count * (Py_ssize_t)sizeof(double) || v->itemsize != sizeof(double)) {
      PyErr_SetString(PyExc_ValueError, "ekf_predict: an array has the wrong size");
      return nullptr;
    }
    return static_cast<double*>(v->buf);
  }
};

static PyObject* ekf_predict(PyObject*, PyObject* args) {
  PyObject *model_obj, *data_obj, *cap, *o[9];
  double dt;
  if (!PyArg_ParseTuple(args, "OOdOOOOOOOOOO", &model_obj, &data_obj, &dt, &o[0], &o[1], &o[2],
                        &o[3], &o[4], &o[5], &o[6], &o[7], &o[8], &cap))
    return nullptr;
  bp::object mo{bp::handle<>(bp::borrowed(model_obj))};
  bp::object dobj{bp::handle<>(bp::borrowed(data_obj))};
  bp::extract<const Model&> em(mo);
  bp::extract<Data&> ed(dobj);
  if (!em.check() || !ed.check()) {
    PyErr_SetString(PyExc_TypeError, "ekf_predict: give a pinocchio.Model and a pinocchio.Data");
    return nullptr;
  }
  const Model& model = em();
  Data& data = ed();
  const long long nq = model.nq, nv = model.nv, n = nq + nv, nu = nv;
  if (nq != nv) {
    PyErr_SetString(PyExc_ValueError, "ekf_predict: the model needs nq == nv");
    return nullptr;
  }
  dgemm_t dgemm = reinterpret_cast<dgemm_t>(PyCapsule_GetPointer(cap, PyCapsule_GetName(cap)));
  if (dgemm == nullptr) return nullptr;
  Buffers bufs;
  // mean [n], P [n, n], u [nu], Q [n, n] in; x_next [n], Fx [n, n], Fu [n, nu],
  // P_next [n, n], T [n, n] (scratch) out
  const double* mean = bufs.get(o[0], n, false);
  const double* P = mean ? bufs.get(o[1], n * n, false) : nullptr;
  const double* u = P ? bufs.get(o[2], nu, false) : nullptr;
  const double* Q = u ? bufs.get(o[3], n * n, false) : nullptr;
  double* x_next = Q ? bufs.get(o[4], n, true) : nullptr;
  double* Fx = x_next ? bufs.get(o[5], n * n, true) : nullptr;
  double* Fu = Fx ? bufs.get(o[6], n * nu, true) : nullptr;
  double* P_next = Fu ? bufs.get(o[7], n * n, true) : nullptr;
  double* T = P_next ? bufs.get(o[8], n * n, true) : nullptr;
  if (T == nullptr) return nullptr;
  {
    Eigen::Map<const Eigen::VectorXd> q(mean, nq), v(mean + nq, nv), tau(u, nv);
    ConstRef qr(q), vr(v), ur(tau);
    pinocchio::computeABADerivatives(model, data, qr, vr, ur);
  }
  const double* ddq = data.ddq.data();
  const double* da_dq = data.ddq_dq.data();  // row-major, as knot() reads them
  const double* da_dv = data.ddq_dv.data();
  const double* minv = data.Minv.data();
  for (long long i = 0; i < nv; ++i) x_next[nq + i] = ddq[i] * dt + mean[nq + i];
  for (long long i = 0; i < nq; ++i) x_next[i] = x_next[nq + i] * dt + mean[i];
  for (long long i = 0; i < nv; ++i) {
    for (long long j = 0; j < nq; ++j) Fx[(nq + i) * n + j] = dt * da_dq[i * nq + j];
    for (long long j = 0; j < nv; ++j) Fx[(nq + i) * n + nq + j] = dt * da_dv[i * nv + j];
    Fx[(nq + i) * n + nq + i] += 1.0;
    for (long long j = 0; j < nv; ++j) Fu[(nq + i) * nu + j] = dt * minv[i * nv + j];
  }
  for (long long i = 0; i < nq; ++i) {
    for (long long j = 0; j < n; ++j) Fx[i * n + j] = dt * Fx[(nq + i) * n + j];
    Fx[i * n + i] += 1.0;
    for (long long j = 0; j < nv; ++j) Fu[i * nu + j] = dt * Fu[(nq + i) * nu + j];
  }
  // T = Fx @ P as numba calls it: gemm('n', 'n', n, m, k, 1, P, n, Fx, k, 0, T, n)
  const char nt = 'n';
  const int ni = (int)n;
  const double one = 1.0, zero = 0.0;
  dgemm(&nt, &nt, &ni, &ni, &ni, &one, P, &ni, Fx, &ni, &zero, T, &ni);
  for (long long i = 0; i < n; ++i) {
    for (long long j = 0; j <= i; ++j) {
      double s = Q[i * n + j];
      for (long long k = 0; k < n; ++k) s += T[i * n + k] * Fx[j * n + k];
      P_next[i * n + j] = s;
    }
  }
  for (long long i = 0; i < n; ++i)
    for (long long j = i + 1; j < n; ++j) P_next[i * n + j] = P_next[j * n + i];
  Py_RETURN_NONE;
}


// backward_sweep: evtele.control._kernels.backward_sweep (the Riccati recursion of iLQG)
// operation for operation, in the same order, with the box step of its knots
// (box_clamped_step and what it calls), so every number is the numba kernel's bit for bit
// (compiled without FMA contraction, as numba compiles; tests/test_native.py compares the
// bits). Matrices are C-contiguous: a[i, j] = a[i * ld + j] with ld the row length.
namespace sweep {

enum { DONE = 0, NEEDS_QP = 1, NOT_PD = 2, ZERO_DIVISION = 3 };

// evtele._linalg.cholesky_lower on the n x n matrix A (row length lda) into L (ldl)
static inline bool cholesky_lower(long long n, const double* A, long long lda, double* L, long long ldl) {
  for (long long i = 0; i < n; ++i) {
    for (long long j = 0; j <= i; ++j) {
      double s = A[i * lda + j];
      for (long long k = 0; k < j; ++k) s -= L[i * ldl + k] * L[j * ldl + k];
      if (i == j) {
        if (!(s > 0.0)) return false;
        L[i * ldl + i] = std::sqrt(s);
      } else {
        L[i * ldl + j] = s / L[j * ldl + j];
      }
    }
    for (long long j = i + 1; j < n; ++j) L[i * ldl + j] = 0.0;
  }
  return true;
}

// _chol_solve_neg: out = -(L L^T)^-1 b; out may be b
static inline void chol_solve_neg(long long n, const double* L, long long ldl, const double* b,
                           double* out) {
  for (long long i = 0; i < n; ++i) {  // forward_substitution
    double s = b[i];
    for (long long k = 0; k < i; ++k) s -= L[i * ldl + k] * out[k];
    out[i] = s / L[i * ldl + i];
  }
  for (long long i = n - 1; i >= 0; --i) {
    double s = out[i];
    for (long long p = i + 1; p < n; ++p) s -= L[p * ldl + i] * out[p];
    out[i] = s / L[i * ldl + i];
  }
  for (long long i = 0; i < n; ++i) out[i] = -out[i];
}

// _q_grad_hess: g = lg + M^T vx, H = lh + M^T VM (M: [nx, n], VM: [nx, n], H: [n, n])
static inline void q_grad_hess(long long n, long long nx, const double* lg, const double* lh,
                        const double* M, const double* vx, const double* VM, double* g,
                        double* H) {
  for (long long i = 0; i < n; ++i) {
    double s = lg[i];
    for (long long p = 0; p < nx; ++p) s += M[p * n + i] * vx[p];
    g[i] = s;
    for (long long j = i; j < n; ++j) {
      double h = lh[i * n + j];
      for (long long p = 0; p < nx; ++p) h += M[p * n + i] * VM[p * n + j];
      H[i * n + j] = h;
      H[j * n + i] = h;
    }
  }
}

struct Args {
  long long nx, nu;
  double mu, xreg, kkt_tol;
  const double *Fx, *Fu, *lx, *lu, *lxx, *luu, *lux, *us, *lohi, *gaps;
  double *Vx, *Vxx, *k, *K, *Qx, *Qu, *Qxx, *Quu, *Qux, *Hreg, *L, *VA, *VB, *col, *dV, *box;
  bool* clamped;
  long long* nbox;
  signed char* side;
  bool has_limits, has_gaps;
};

// knot_q at knot t
template <long long NX, long long NU>
static void knot_q(const Args& a, long long t) {
  const long long nx = NX > 0 ? NX : a.nx, nu = NU > 0 ? NU : a.nu;
  const double* A = a.Fx + t * nx * nx;
  const double* B = a.Fu + t * nx * nu;
  const double* vx = a.Vx + (t + 1) * nx;
  const double* vxx = a.Vxx + (t + 1) * nx * nx;
  for (long long i = 0; i < nx; ++i) {
    for (long long j = 0; j < nx; ++j) {
      double s = 0.0;
      for (long long p = 0; p < nx; ++p) s += vxx[i * nx + p] * A[p * nx + j];
      a.VA[i * nx + j] = s;
    }
    for (long long j = 0; j < nu; ++j) {
      double s = 0.0;
      for (long long p = 0; p < nx; ++p) s += vxx[i * nx + p] * B[p * nu + j];
      a.VB[i * nu + j] = s;
    }
  }
  q_grad_hess(nx, nx, a.lx + t * nx, a.lxx + t * nx * nx, A, vx, a.VA, a.Qx, a.Qxx);
  q_grad_hess(nu, nx, a.lu + t * nu, a.luu + t * nu * nu, B, vx, a.VB, a.Qu, a.Quu);
  for (long long i = 0; i < nu; ++i) {
    for (long long j = 0; j < nx; ++j) {
      double s = a.lux[(t * nu + i) * nx + j];
      for (long long p = 0; p < nx; ++p) s += B[p * nu + i] * a.VA[p * nx + j];
      a.Qux[i * nx + j] = s;
    }
  }
}

// finish_knot at knot t
template <long long NX, long long NU>
static void finish_knot(const Args& a, long long t) {
  const long long nx = NX > 0 ? NX : a.nx, nu = NU > 0 ? NU : a.nu;
  const double* kt = a.k + t * nu;
  const double* Kt = a.K + t * nu * nx;
  const double *Qu = a.Qu, *Quu = a.Quu, *Qux = a.Qux;
  double d1 = 0.0, d2 = 0.0;
  for (long long i = 0; i < nu; ++i) {
    double s = 0.0;
    for (long long j = 0; j < nu; ++j) s += Quu[i * nu + j] * kt[j];
    d2 += 0.5 * kt[i] * s;
    d1 += kt[i] * Qu[i];
  }
  a.dV[0] += d1;
  a.dV[1] += d2;
  double* Vx = a.Vx + t * nx;
  double* Vxx = a.Vxx + t * nx * nx;
  for (long long c = 0; c < nx; ++c) {
    double s = a.Qx[c];
    for (long long i = 0; i < nu; ++i) {
      double w = Qu[i];
      for (long long j = 0; j < nu; ++j) w += Quu[i * nu + j] * kt[j];
      s += Kt[i * nx + c] * w + Qux[i * nx + c] * kt[i];
    }
    Vx[c] = s;
  }
  for (long long c = 0; c < nx; ++c) {
    for (long long b = c; b < nx; ++b) {
      double s = a.Qxx[c * nx + b];
      for (long long i = 0; i < nu; ++i) {
        double w = 0.0;
        for (long long j = 0; j < nu; ++j) w += Quu[i * nu + j] * Kt[j * nx + b];
        s += Kt[i * nx + c] * (w + Qux[i * nx + b]) + Qux[i * nx + c] * Kt[i * nx + b];
      }
      Vxx[c * nx + b] = s;
      Vxx[b * nx + c] = s;
    }
    Vxx[c * nx + c] += a.xreg;
  }
}

// add_gap_term at knot t
template <long long NX, long long NU>
static void add_gap_term(const Args& a, long long t) {
  const long long nx = NX > 0 ? NX : a.nx;
  for (long long c = 0; c < nx; ++c) {
    double s = 0.0;
    for (long long b = 0; b < nx; ++b) s += a.Vxx[(t * nx + c) * nx + b] * a.gaps[t * nx + b];
    a.Vx[t * nx + c] += s;
  }
}

// _kkt
static inline double kkt(long long n, const double* H, const double* g, const double* lo,
                  const double* hi, const double* y) {
  double worst = 0.0;
  for (long long i = 0; i < n; ++i) {
    double s = g[i];
    for (long long j = 0; j < n; ++j) s += H[i * n + j] * y[j];
    double p = y[i] - s;
    if (p < lo[i])
      p = lo[i];
    else if (p > hi[i])
      p = hi[i];
    double e = std::fabs(y[i] - p);
    if (e > worst) worst = e;
  }
  return worst;
}

// _mark_clamped
static inline void mark_clamped(long long n, const double* H, const double* g, const double* lo,
                         const double* hi, const double* y, bool* clamped) {
  for (long long i = 0; i < n; ++i) {
    double s = g[i];
    for (long long j = 0; j < n; ++j) s += H[i * n + j] * y[j];
    double tol = 1e-9 * (1.0 + std::fabs(y[i]));
    clamped[i] = (y[i] - lo[i] <= tol && s > 0.0) || (hi[i] - y[i] <= tol && s < 0.0);
  }
}

// _free_solve: out_f = H_ff^-1 rhs_f; Hf, Lf: [n, n] scratch (their top-left m x m used)
static inline bool free_solve(long long n, const double* H, const bool* clamped, const double* rhs,
                       double* out, double* Hf, double* Lf, double* col) {
  long long m = 0;
  for (long long i = 0; i < n; ++i) {
    if (!clamped[i]) {
      long long m2 = 0;
      for (long long j = 0; j < n; ++j) {
        if (!clamped[j]) {
          Hf[m * n + m2] = H[i * n + j];
          ++m2;
        }
      }
      col[m] = rhs[i];
      ++m;
    }
  }
  if (m == 0) return true;
  if (!cholesky_lower(m, Hf, n, Lf, n)) return false;
  chol_solve_neg(m, Lf, n, col, col);
  m = 0;
  for (long long i = 0; i < n; ++i) {
    if (!clamped[i]) {
      out[i] = -col[m];
      ++m;
    }
  }
  return true;
}

// box_polish; returns kkt (polished is not used by the sweep)
static inline double box_polish(long long n, const double* H, const double* g, const double* lo,
                         const double* hi, double* y, bool* clamped, double* yp, double* Hf,
                         double* Lf, double* col, double* rhs) {
  mark_clamped(n, H, g, lo, hi, y, clamped);
  double k0 = kkt(n, H, g, lo, hi, y);
  for (long long i = 0; i < n; ++i) {
    if (clamped[i])
      yp[i] = y[i] - lo[i] < hi[i] - y[i] ? lo[i] : hi[i];
    else
      yp[i] = 0.0;
  }
  for (long long i = 0; i < n; ++i) {
    double s = -g[i];
    for (long long j = 0; j < n; ++j)
      if (clamped[j]) s -= H[i * n + j] * yp[j];
    rhs[i] = s;
  }
  if (!free_solve(n, H, clamped, rhs, yp, Hf, Lf, col)) return k0;
  for (long long i = 0; i < n; ++i)
    if (yp[i] < lo[i] || yp[i] > hi[i]) return k0;
  double k1 = kkt(n, H, g, lo, hi, yp);
  if (k1 <= k0) {
    for (long long i = 0; i < n; ++i) y[i] = yp[i];
    mark_clamped(n, H, g, lo, hi, y, clamped);
    return k1;
  }
  return k0;
}

// box_scale; -1: numba would raise ZeroDivisionError (a diagonal of H is +inf)
static inline int box_scale(long long n, const double* H, const double* g, const double* lower,
                     const double* upper, double* Hs, double* gs, double* lo_s, double* hi_s,
                     double* D) {
  for (long long i = 0; i < n; ++i) {
    if (!(H[i * n + i] > 0.0)) return 0;
    D[i] = 1.0 / std::sqrt(H[i * n + i]);
  }
  double s = 1.0;
  for (long long i = 0; i < n; ++i) {
    double v = std::fabs(g[i] * D[i]);
    if (v > s) s = v;
  }
  for (long long i = 0; i < n; ++i) {
    gs[i] = g[i] * D[i] / s;
    for (long long j = 0; j < n; ++j) Hs[i * n + j] = H[i * n + j] * D[i] * D[j] / s;
    double lo = lower[i] > -1e20 ? lower[i] : -1e20;
    double hi = upper[i] < 1e20 ? upper[i] : 1e20;
    if (D[i] == 0.0) return -1;
    lo_s[i] = lo / D[i];
    hi_s[i] = hi / D[i];
  }
  return 1;
}

// box_clamped_step at knot t: 1 done, 0 not optimal (the caller's QP), -1 ZeroDivisionError
template <long long NX, long long NU>
static int box_clamped_step(const Args& a, long long t) {
  const long long nx = NX > 0 ? NX : a.nx, nu = NU > 0 ? NU : a.nu;
  const double* H = a.Hreg;
  double* Hs = a.box;
  double* Hf = a.box + nu * nu;
  double* Lf = a.box + 2 * nu * nu;
  double* V = a.box + 3 * nu * nu;
  double *gs = V, *lo_s = V + nu, *hi_s = V + 2 * nu, *D = V + 3 * nu, *y = V + 4 * nu,
         *yp = V + 5 * nu, *lo = V + 6 * nu, *hi = V + 7 * nu, *colb = V + 8 * nu,
         *rhs = V + 9 * nu;
  bool* clamped = a.clamped;
  const double* ut = a.us + t * nu;
  double* kt = a.k + t * nu;
  signed char* st = a.side + t * nu;
  for (long long i = 0; i < nu; ++i) {
    lo[i] = a.lohi[i] - ut[i];
    hi[i] = a.lohi[nu + i] - ut[i];
  }
  int sc = box_scale(nu, H, a.Qu, lo, hi, Hs, gs, lo_s, hi_s, D);
  if (sc <= 0) return sc;
  for (long long i = 0; i < nu; ++i) {
    if (D[i] == 0.0) return -1;
    double v = kt[i] / D[i];
    if (v < lo_s[i])
      v = lo_s[i];
    else if (v > hi_s[i])
      v = hi_s[i];
    y[i] = v;
  }
  double kk = box_polish(nu, Hs, gs, lo_s, hi_s, y, clamped, yp, Hf, Lf, colb, rhs);
  if (!(kk <= a.kkt_tol)) {
    bool any_side = false;
    for (long long i = 0; i < nu; ++i) {
      clamped[i] = st[i] != 0;
      any_side = any_side || clamped[i];
    }
    if (!any_side) return 0;
    for (long long i = 0; i < nu; ++i) yp[i] = st[i] < 0 ? lo_s[i] : (st[i] > 0 ? hi_s[i] : 0.0);
    for (long long i = 0; i < nu; ++i) {
      double acc = -gs[i];
      for (long long j = 0; j < nu; ++j)
        if (clamped[j]) acc -= Hs[i * nu + j] * yp[j];
      rhs[i] = acc;
    }
    if (!free_solve(nu, Hs, clamped, rhs, yp, Hf, Lf, colb)) return 0;
    for (long long i = 0; i < nu; ++i) {
      double v = yp[i];
      y[i] = v < lo_s[i] ? lo_s[i] : (v > hi_s[i] ? hi_s[i] : v);
    }
    kk = box_polish(nu, Hs, gs, lo_s, hi_s, y, clamped, yp, Hf, Lf, colb, rhs);
    if (!(kk <= a.kkt_tol)) return 0;
  }
  for (long long i = 0; i < nu; ++i) {  // box_unscale(y, D, lo, hi, lo_s, clamped, k[t])
    if (clamped[i]) {
      if (D[i] == 0.0) return -1;
      double hs = hi[i] / D[i];
      kt[i] = y[i] - lo_s[i] <= hs - y[i] ? lo[i] : hi[i];
    } else {
      double v = D[i] * y[i];
      if (v < lo[i])
        v = lo[i];
      else if (v > hi[i])
        v = hi[i];
      kt[i] = v;
    }
  }
  for (long long i = 0; i < nu; ++i) st[i] = !clamped[i] ? 0 : (y[i] <= lo_s[i] ? -1 : 1);
  double* Kt = a.K + t * nu * nx;
  for (long long c = 0; c < nx; ++c) {
    for (long long i = 0; i < nu; ++i) {
      rhs[i] = a.Qux[i * nx + c];
      yp[i] = 0.0;
    }
    if (!free_solve(nu, H, clamped, rhs, yp, Hf, Lf, colb)) return 0;
    for (long long i = 0; i < nu; ++i) Kt[i * nx + c] = clamped[i] ? 0.0 : -yp[i];
  }
  return 1;
}

// backward_sweep from t_start down to 0; returns (code, t)
template <long long NX, long long NU>
static int run(const Args& a, long long t_start, long long* t_out) {
  const long long nx = NX > 0 ? NX : a.nx, nu = NU > 0 ? NU : a.nu;
  for (long long t = t_start; t >= 0; --t) {
    knot_q<NX, NU>(a, t);
    for (long long i = 0; i < nu; ++i) {
      for (long long j = 0; j < nu; ++j) a.Hreg[i * nu + j] = a.Quu[i * nu + j];
      a.Hreg[i * nu + i] += a.mu;
    }
    if (!cholesky_lower(nu, a.Hreg, nu, a.L, nu)) {
      *t_out = t;
      return NOT_PD;
    }
    chol_solve_neg(nu, a.L, nu, a.Qu, a.k + t * nu);
    double* Kt = a.K + t * nu * nx;
    for (long long c = 0; c < nx; ++c) {  // _chol_solve_neg_mat(L, Qux, K[t], col)
      for (long long i = 0; i < nu; ++i) a.col[i] = a.Qux[i * nx + c];
      chol_solve_neg(nu, a.L, nu, a.col, a.col);
      for (long long i = 0; i < nu; ++i) Kt[i * nx + c] = a.col[i];
    }
    if (a.has_limits) {
      bool out = false;
      for (long long i = 0; i < nu; ++i) {
        double ui = a.us[t * nu + i] + a.k[t * nu + i];
        if (ui < a.lohi[i] || ui > a.lohi[nu + i]) out = true;
      }
      if (out) {
        int r = box_clamped_step<NX, NU>(a, t);
        if (r < 0) {
          *t_out = t;
          return ZERO_DIVISION;
        }
        if (r == 0) {
          *t_out = t;
          return NEEDS_QP;
        }
        a.nbox[0] += 1;
      }
    }
    finish_knot<NX, NU>(a, t);
    if (a.has_gaps) add_gap_term<NX, NU>(a, t);
  }
  *t_out = -1;
  return DONE;
}

}  // namespace sweep

// An array argument of backward_sweep: C-contiguous, of the item format `fmt`, `ndim`
// dimensions; dims[i] >= 0 must match exactly, dims[0] may be a minimum (min_rows).
struct ArrayArgs {
  Py_buffer b[32];
  int n = 0;
  ~ArrayArgs() {
    for (int i = 0; i < n; ++i) PyBuffer_Release(&b[i]);
  }
  void* get(PyObject* o, const char* name, char fmt, int ndim, const long long* dims,
            long long min_rows, bool writable) {
    Py_buffer* v = &b[n];
    int flags = PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | (writable ? PyBUF_WRITABLE : 0);
    if (PyObject_GetBuffer(o, v, flags) != 0) return nullptr;
    ++n;
    const char* f = v->format ? v->format : "B";
    if (f[0] == '@' || f[0] == '=' || f[0] == '<') ++f;
    // int64 is 'l' where long has 64 bits (Linux), 'q' elsewhere
    const bool same = f[0] == fmt || (fmt == 'q' && f[0] == 'l' && sizeof(long) == 8);
    bool ok = same && f[1] == '\0' && v->ndim == ndim;
    for (int i = 0; ok && i < ndim; ++i) {
      if (i == 0 && min_rows >= 0)
        ok = v->shape[0] >= min_rows;
      else
        ok = v->shape[i] == dims[i];
    }
    if (!ok) {
      PyErr_Format(PyExc_ValueError, "backward_sweep: %s has the wrong type or shape", name);
      return nullptr;
    }
    return v->buf;
  }
};

// backward_sweep(t_start, mu, xreg, Fx, ..., side): the arguments of
// evtele.control._kernels.backward_sweep in its order; returns (code, t) like it, except
// that code 3 means the numba kernel would have raised ZeroDivisionError at knot t.
static PyObject* backward_sweep(PyObject*, PyObject* args) {
  long long t_start;
  double mu, xreg, kkt_tol;
  int has_limits, has_gaps;
  PyObject *o_Fx, *o_Fu, *o_lx, *o_lu, *o_lxx, *o_luu, *o_lux, *o_Vx, *o_Vxx, *o_k, *o_K, *o_us,
      *o_lohi, *o_Qx, *o_Qu, *o_Qxx, *o_Quu, *o_Qux, *o_Hreg, *o_L, *o_VA, *o_VB, *o_col, *o_dV,
      *o_gaps, *o_box, *o_clamped, *o_nbox, *o_side;
  if (!PyArg_ParseTuple(args, "LddOOOOOOOOOOOOOpOOOOOOOOOOOOpOOdOO", &t_start, &mu, &xreg, &o_Fx,
                        &o_Fu, &o_lx, &o_lu, &o_lxx, &o_luu, &o_lux, &o_Vx, &o_Vxx, &o_k, &o_K,
                        &o_us, &o_lohi, &has_limits, &o_Qx, &o_Qu, &o_Qxx, &o_Quu, &o_Qux,
                        &o_Hreg, &o_L, &o_VA, &o_VB, &o_col, &o_dV, &o_gaps, &has_gaps, &o_box,
                        &o_clamped, &kkt_tol, &o_nbox, &o_side))
    return nullptr;
  ArrayArgs A;
  Py_buffer probe;
  if (PyObject_GetBuffer(o_Qx, &probe, PyBUF_C_CONTIGUOUS) != 0) return nullptr;
  const long long nx = probe.len / (long long)sizeof(double);
  PyBuffer_Release(&probe);
  if (PyObject_GetBuffer(o_Qu, &probe, PyBUF_C_CONTIGUOUS) != 0) return nullptr;
  const long long nu = probe.len / (long long)sizeof(double);
  PyBuffer_Release(&probe);
  const long long R = t_start + 1;  // rows the knots t_start .. 0 read or write
  if (t_start < 0 || nx <= 0 || nu <= 0) {
    PyErr_SetString(PyExc_ValueError, "backward_sweep: t_start, nx and nu must be positive");
    return nullptr;
  }
  const long long d_x[] = {0, nx}, d_u[] = {0, nu}, d_xx[] = {0, nx, nx}, d_xu[] = {0, nx, nu},
                  d_uu[] = {0, nu, nu}, d_ux[] = {0, nu, nx}, d_lohi[] = {2, nu},
                  d_nx[] = {nx}, d_nu[] = {nu}, d_mxx[] = {nx, nx}, d_muu[] = {nu, nu},
                  d_mux[] = {nu, nx}, d_mxu[] = {nx, nu}, d_2[] = {2}, d_1[] = {1},
                  d_box[] = {3 * nu + 10, nu};
  sweep::Args a;
  a.nx = nx;
  a.nu = nu;
  a.mu = mu;
  a.xreg = xreg;
  a.kkt_tol = kkt_tol;
  a.has_limits = has_limits != 0;
  a.has_gaps = has_gaps != 0;
  bool ok = (a.Fx = (const double*)A.get(o_Fx, "Fx", 'd', 3, d_xx, R, false)) &&
            (a.Fu = (const double*)A.get(o_Fu, "Fu", 'd', 3, d_xu, R, false)) &&
            (a.lx = (const double*)A.get(o_lx, "lx", 'd', 2, d_x, R, false)) &&
            (a.lu = (const double*)A.get(o_lu, "lu", 'd', 2, d_u, R, false)) &&
            (a.lxx = (const double*)A.get(o_lxx, "lxx", 'd', 3, d_xx, R, false)) &&
            (a.luu = (const double*)A.get(o_luu, "luu", 'd', 3, d_uu, R, false)) &&
            (a.lux = (const double*)A.get(o_lux, "lux", 'd', 3, d_ux, R, false)) &&
            (a.Vx = (double*)A.get(o_Vx, "Vx", 'd', 2, d_x, R + 1, true)) &&
            (a.Vxx = (double*)A.get(o_Vxx, "Vxx", 'd', 3, d_xx, R + 1, true)) &&
            (a.k = (double*)A.get(o_k, "k", 'd', 2, d_u, R, true)) &&
            (a.K = (double*)A.get(o_K, "K", 'd', 3, d_ux, R, true)) &&
            (a.us = (const double*)A.get(o_us, "us", 'd', 2, d_u, R, false)) &&
            (a.lohi = (const double*)A.get(o_lohi, "lohi", 'd', 2, d_lohi, -1, false)) &&
            (a.Qx = (double*)A.get(o_Qx, "Qx", 'd', 1, d_nx, -1, true)) &&
            (a.Qu = (double*)A.get(o_Qu, "Qu", 'd', 1, d_nu, -1, true)) &&
            (a.Qxx = (double*)A.get(o_Qxx, "Qxx", 'd', 2, d_mxx, -1, true)) &&
            (a.Quu = (double*)A.get(o_Quu, "Quu", 'd', 2, d_muu, -1, true)) &&
            (a.Qux = (double*)A.get(o_Qux, "Qux", 'd', 2, d_mux, -1, true)) &&
            (a.Hreg = (double*)A.get(o_Hreg, "Hreg", 'd', 2, d_muu, -1, true)) &&
            (a.L = (double*)A.get(o_L, "L", 'd', 2, d_muu, -1, true)) &&
            (a.VA = (double*)A.get(o_VA, "VA", 'd', 2, d_mxx, -1, true)) &&
            (a.VB = (double*)A.get(o_VB, "VB", 'd', 2, d_mxu, -1, true)) &&
            (a.col = (double*)A.get(o_col, "col", 'd', 1, d_nu, -1, true)) &&
            (a.dV = (double*)A.get(o_dV, "dV", 'd', 1, d_2, -1, true)) &&
            (a.gaps = (const double*)A.get(o_gaps, "gaps", 'd', 2, d_x, R, false)) &&
            (a.box = (double*)A.get(o_box, "box", 'd', 2, d_box, -1, true)) &&
            (a.clamped = (bool*)A.get(o_clamped, "clamped", '?', 1, d_nu, -1, true)) &&
            (a.nbox = (long long*)A.get(o_nbox, "nbox", 'q', 1, d_1, -1, true)) &&
            (a.side = (signed char*)A.get(o_side, "side", 'b', 2, d_u, R, true));
  if (!ok) {
    if (!PyErr_Occurred())
      PyErr_SetString(PyExc_ValueError, "backward_sweep: an array has the wrong type or shape");
    return nullptr;
  }
  long long t = -1;
  int code;
  Py_BEGIN_ALLOW_THREADS
  // the sizes of the shipped robots as constants (the loops unrolled; the same operations)
  if (nx == 4 && nu == 2)
    code = sweep::run<4, 2>(a, t_start, &t);
  else if (nx == 12 && nu == 6)
    code = sweep::run<12, 6>(a, t_start, &t);
  else if (nx == 14 && nu == 7)
    code = sweep::run<14, 7>(a, t_start, &t);
  else
    code = sweep::run<0, 0>(a, t_start, &t);
  Py_END_ALLOW_THREADS
  return Py_BuildValue("(iL)", code, t);
}

static PyMethodDef methods[] = {
    {"rollout", rollout, METH_VARARGS,
     "rollout(model, data, T, nq, nv, nx, nu, xs_addr, us_addr, tab_addr, jac)"},
    {"ekf_predict", ekf_predict, METH_VARARGS,
     "ekf_predict(model, data, dt, mean, P, u, Q, x_next, Fx, Fu, P_next, T, dgemm_capsule)"},
    {"backward_sweep", backward_sweep, METH_VARARGS,
     "backward_sweep(t_start, mu, xreg, Fx, ..., side): the numba kernel's arguments"},
    {nullptr, nullptr, 0, nullptr}};
static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_pinloop", nullptr, -1, methods};
PyMODINIT_FUNC PyInit__pinloop(void) { return PyModule_Create(&module); }
