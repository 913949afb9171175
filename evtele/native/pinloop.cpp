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

static PyMethodDef methods[] = {
    {"rollout", rollout, METH_VARARGS,
     "rollout(model, data, T, nq, nv, nx, nu, xs_addr, us_addr, tab_addr, jac)"},
    {"ekf_predict", ekf_predict, METH_VARARGS,
     "ekf_predict(model, data, dt, mean, P, u, Q, x_next, Fx, Fu, P_next, T, dgemm_capsule)"},
    {nullptr, nullptr, 0, nullptr}};
static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_pinloop", nullptr, -1, methods};
PyMODINIT_FUNC PyInit__pinloop(void) { return PyModule_Create(&module); }
