/*
 * The reference port (ref_filter.c's arithmetic), except that it writes into its params
 * (a const pointer) after each call: lam becomes 99. cbfverify's tests check that
 * `cbfverify check --c-library` names it instead of judging later calls with lam = 99.
 * Build: cc -O2 -fPIC -shared writes_params.c -o libwrites_params.so -lm
 */
#include <stddef.h>

void cbf_filter(const double *p, const double *v, const double *u_nom,
                double *u_out, size_t n, const double *params);

void cbf_filter_writes_params(const double *p, const double *v, const double *u_nom,
                              double *u_out, size_t n, const double *params)
{
    cbf_filter(p, v, u_nom, u_out, n, params);
    ((double *)params)[0] = 99.0;
}
